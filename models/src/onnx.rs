//! A small ONNX graph writer over `tract_onnx::pb` (the ONNX protobuf types) + prost.

use prost::Message;
use tract_onnx::pb;

/// Opset the generated graphs are written for (`ReduceMean` takes `axes` as an attribute).
pub const OPSET: i64 = 13;
/// ONNX IR version matching opset 13 (ONNX 1.8+).
pub const IR_VERSION: i64 = 7;

const FLOAT: i32 = 1;
const INT64: i32 = 7;
const INT8: i32 = 3;

/// Collects nodes and initializers; names outputs `<op>_<n>` unless told otherwise.
#[derive(Default)]
pub struct GraphBuilder {
    pub nodes: Vec<pb::NodeProto>,
    pub initializers: Vec<pb::TensorProto>,
    counter: usize,
}

impl GraphBuilder {
    fn fresh(&mut self, stem: &str) -> String {
        self.counter += 1;
        format!("{stem}_{}", self.counter)
    }

    /// Adds an f32 initializer and returns its name.
    pub fn init_f32(&mut self, stem: &str, dims: &[usize], data: &[f32]) -> String {
        assert_eq!(
            dims.iter().product::<usize>(),
            data.len(),
            "{stem}: dims vs data"
        );
        let name = self.fresh(stem);
        let raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: FLOAT,
            raw_data,
            ..Default::default()
        });
        name
    }

    /// Adds an i8 initializer and returns its name.
    pub fn init_i8(&mut self, stem: &str, dims: &[usize], data: &[i8]) -> String {
        assert_eq!(
            dims.iter().product::<usize>(),
            data.len(),
            "{stem}: dims vs data"
        );
        let name = self.fresh(stem);
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: INT8,
            raw_data: data.iter().map(|&v| v as u8).collect(),
            ..Default::default()
        });
        name
    }

    /// Adds an i64 initializer and returns its name.
    pub fn init_i64(&mut self, stem: &str, data: &[i64]) -> String {
        let name = self.fresh(stem);
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: INT64,
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name
    }

    /// Adds a one-output node; `output` names it (graph outputs) or `None` for a fresh name.
    pub fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<pb::AttributeProto>,
        output: Option<&str>,
    ) -> String {
        let out = match output {
            Some(o) => o.to_string(),
            None => self.fresh(&op.to_ascii_lowercase()),
        };
        let name = format!("{op}:{out}");
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name,
            op_type: op.to_string(),
            attribute: attrs,
            ..Default::default()
        });
        out
    }
}

pub fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

pub fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

pub fn attr_float(name: &str, v: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f: v,
        ..Default::default()
    }
}

/// A float tensor ValueInfo with a fully static shape.
pub fn value_info(name: &str, dims: &[usize]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value as DimV, Dimension};
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            value: Some(DimV::DimValue(d as i64)),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// A float tensor ValueInfo of unknown shape (for extra, e.g. calibration, outputs).
pub fn value_info_any(name: &str) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: FLOAT,
                shape: None,
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Wraps a graph into a model with `metadata_props`.
pub fn model(
    graph_name: &str,
    g: GraphBuilder,
    inputs: Vec<pb::ValueInfoProto>,
    outputs: Vec<pb::ValueInfoProto>,
    metadata: &[(String, String)],
) -> pb::ModelProto {
    pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "kprl-models".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(pb::GraphProto {
            node: g.nodes,
            name: graph_name.to_string(),
            initializer: g.initializers,
            input: inputs,
            output: outputs,
            ..Default::default()
        }),
        metadata_props: metadata
            .iter()
            .map(|(k, v)| pb::StringStringEntryProto {
                key: k.clone(),
                value: v.clone(),
            })
            .collect(),
        ..Default::default()
    }
}

pub fn encode(m: &pb::ModelProto) -> Vec<u8> {
    m.encode_to_vec()
}

/// Parses an ONNX file's bytes (to edit a generated model, e.g. in tests).
pub fn decode(bytes: &[u8]) -> Result<pb::ModelProto, prost::DecodeError> {
    pb::ModelProto::decode(bytes)
}
