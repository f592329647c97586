//! The ONNX policy (the trained KeypointRL step function), run by tract.
//!
//! The trainer (the `train` crate) writes its weights as safetensors; `models` turns them
//! into an ONNX *step function* that meets [`contract`]: this step's features and the
//! recurrent state in, the action logits, the value and the next state out. The runtime
//! keeps the state between steps and zeroes it at every episode start.
//!
//! Loading checks every input and output name and shape against the extractor the loop
//! runs with (the global descriptor size must agree), and refuses a file that does not meet
//! the contract, naming what is wrong.

use std::path::Path;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::SimpleState;
use tract_onnx::tract_hir::infer::Factoid;

use crate::features::{MatchRule, MATCH_FEATURE_DIM, MAX_KEYPOINTS, PAPER_KEYPOINTS};
use crate::onnx_extractor::{metadata_props, output_names};
use crate::policy::ActionSelection;
use crate::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};

/// Names, shapes and metadata of a kprl policy ONNX file.
///
/// Inputs (all f32): `matches` `[1, K, 8]` (the paper's per-match rows, zero where there is
/// no match; K = [`META_KEYPOINTS`], the keypoints per image), `mask` `[1, K]` (1 for a match), `g_obs` / `g_goal` `[1, G]` (global
/// descriptors of observation and goal), `w_global` `[1, 1]` (the paper's fusion weight,
/// computed by the runtime), `h_in` `[1, S]` (recurrent state, zeros at episode start),
/// and optionally, last, `template` `[1, 3]` (the goal template search,
/// [`crate::template::TemplateMatch::row`]) for a policy trained with it, or `[1, 9]` (then
/// the loop's scan memory, [`crate::scan_memory::ScanMemory::row`]).
/// Outputs (f32): `logits` `[1, 3]` (forward, left, right), `value` `[1, 1]`, `h_out`
/// `[1, S]`.
/// Metadata: [`META_CONTRACT`] = [`CONTRACT_VERSION`], [`META_NAME`], [`META_GLOBAL_DIM`],
/// [`META_STATE_DIM`], informational [`META_VARIANT`], [`META_TRAINING`].
pub mod contract {
    /// `kprl-policy/2`: K match rows, K = `kprl.keypoints` (required), and the matcher in
    /// `kprl.match_rule` / `kprl.match_threshold` (required).
    pub const CONTRACT_VERSION: &str = "kprl-policy/2";
    /// Still read: 48 match rows; `kprl.keypoints` 48 when present; the ratio test with
    /// `kprl.match_ratio` (absent: 0.8).
    pub const CONTRACT_VERSION_1: &str = "kprl-policy/1";
    pub const IN_MATCHES: &str = "matches";
    pub const IN_MASK: &str = "mask";
    pub const IN_G_OBS: &str = "g_obs";
    pub const IN_G_GOAL: &str = "g_goal";
    pub const IN_W_GLOBAL: &str = "w_global";
    pub const IN_STATE: &str = "h_in";
    pub const OUT_LOGITS: &str = "logits";
    pub const OUT_VALUE: &str = "value";
    pub const OUT_STATE: &str = "h_out";
    /// Inputs in the order the runtime feeds them.
    pub const INPUTS: [&str; 6] = [
        IN_MATCHES,
        IN_MASK,
        IN_G_OBS,
        IN_G_GOAL,
        IN_W_GLOBAL,
        IN_STATE,
    ];
    /// Optional seventh input: the goal template search's row.
    pub const IN_TEMPLATE: &str = "template";
    pub const OUTPUTS: [&str; 3] = [OUT_LOGITS, OUT_VALUE, OUT_STATE];

    pub const META_CONTRACT: &str = "kprl.contract";
    pub const META_NAME: &str = "kprl.name";
    pub const META_GLOBAL_DIM: &str = "kprl.global_dim";
    pub const META_STATE_DIM: &str = "kprl.state_dim";
    pub const META_VARIANT: &str = "kprl.variant";
    pub const META_TRAINING: &str = "kprl.training";
    /// Optional: `"sample"` or `"greedy"`, what `control.action_selection = "auto"` uses;
    /// absent means `"sample"` (a PPO policy is stochastic by training).
    pub const META_ACTION_SELECTION: &str = "kprl.action_selection";
    /// Keypoints per image the policy was trained with (`models.keypoints`): its match
    /// rows and the fusion weight's n_max. Required in `kprl-policy/2`.
    pub const META_KEYPOINTS: &str = "kprl.keypoints";
    /// The matcher during training: `"cosine"` or `"ratio"` (`control.match_rule`).
    pub const META_MATCH_RULE: &str = "kprl.match_rule";
    /// Its threshold (`control.match_min_cosine` or `control.match_ratio`).
    pub const META_MATCH_THRESHOLD: &str = "kprl.match_threshold";
    /// `kprl-policy/1` only: the Lowe ratio; absent means 0.8.
    pub const META_MATCH_RATIO: &str = "kprl.match_ratio";
    /// Optional: `"true"` when the global descriptor carried the colour histogram during
    /// training (`models.colour_histogram`); absent means `"false"`.
    pub const META_COLOUR_HISTOGRAM: &str = "kprl.colour_histogram";
    /// Optional: the goal template score during training (`control.template_score`,
    /// `"learned"` or `"ncc"`); absent means `"ncc"` (older files).
    pub const META_TEMPLATE_SCORE: &str = "kprl.template_score";
    /// Optional: the scan memory's free-space rules during training
    /// (`control.scan_open_min_m`, `scan_stop_min_m`, `scan_extend_to`) as
    /// `"OPEN,STOP,EXTEND"`; absent means off (older files).
    pub const META_SCAN_GATE: &str = "kprl.scan_gate";
}

/// How the policy's observations were made during training. The match rows and n_match
/// depend on both, so the runtime must observe the same way (checked at start-up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainedObservation {
    /// Keypoints per image: the policy's match rows and n_max.
    pub keypoints: usize,
    pub match_rule: MatchRule,
    /// The global descriptor carried the frame's colour histogram
    /// (`models.colour_histogram`).
    pub colour_histogram: bool,
    /// The goal template search's score (`control.template_score`); matters only to a
    /// file with the template input.
    pub template_score: crate::template::TemplateScore,
    /// The scan memory's free-space rules; matters only to a file with the memory input.
    pub scan_gate: crate::scan_memory::OpenGate,
}

impl Default for TrainedObservation {
    /// What the trainer observes with by default.
    fn default() -> Self {
        TrainedObservation {
            keypoints: crate::features::DEFAULT_KEYPOINTS,
            match_rule: MatchRule::default(),
            colour_histogram: false,
            template_score: crate::template::TemplateScore::default(),
            scan_gate: crate::scan_memory::OpenGate::RUNTIME,
        }
    }
}

impl TrainedObservation {
    /// The metadata entries an exporter writes.
    pub fn metadata(&self) -> [(&'static str, String); 6] {
        [
            (contract::META_KEYPOINTS, self.keypoints.to_string()),
            (
                contract::META_MATCH_RULE,
                self.match_rule.kind().to_string(),
            ),
            (
                contract::META_MATCH_THRESHOLD,
                self.match_rule.threshold().to_string(),
            ),
            (
                contract::META_COLOUR_HISTOGRAM,
                self.colour_histogram.to_string(),
            ),
            (
                contract::META_TEMPLATE_SCORE,
                self.template_score.as_str().to_string(),
            ),
            (contract::META_SCAN_GATE, self.scan_gate.to_meta()),
        ]
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyLoadError {
    #[error("{path}: cannot load ONNX policy: {msg}")]
    Tract { path: String, msg: String },
    #[error("{path}: metadata {key}: {msg} (see runtime::onnx_policy::contract)")]
    Metadata {
        path: String,
        key: &'static str,
        msg: String,
    },
    #[error("{path}: input {index} is {found:?}, expected {name:?} (inputs must be {:?}); see runtime::onnx_policy::contract", contract::INPUTS)]
    Input {
        path: String,
        index: usize,
        name: &'static str,
        found: String,
    },
    #[error(
        "{path}: no output named {name:?} (outputs: {found:?}); see runtime::onnx_policy::contract"
    )]
    MissingOutput {
        path: String,
        name: &'static str,
        found: Vec<String>,
    },
    #[error("{path}: {name} has shape {got}, expected {expected}")]
    Shape {
        path: String,
        name: &'static str,
        expected: String,
        got: String,
    },
    #[error(
        "{path}: the policy was trained on {policy}-d global descriptors but the extractor gives \
         {extractor}-d; use the policy trained for this extractor (see models/README.md)"
    )]
    GlobalDim {
        path: String,
        policy: usize,
        extractor: usize,
    },
}

/// A policy ONNX file run by tract, with its recurrent state.
pub struct OnnxPolicy {
    name: String,
    global_dim: usize,
    state_dim: usize,
    /// From `kprl.action_selection` (default sample).
    preferred: ActionSelection,
    /// From `kprl.keypoints` / `kprl.match_rule` / `kprl.match_threshold`.
    trained: TrainedObservation,
    /// Match rows the file takes (its K).
    rows: usize,
    plan: TypedSimpleState,
    outputs: [usize; 3],
    /// Input tensors, allocated at load and overwritten in place every step (6, or 7 with
    /// the template input). tract holds a second reference to each only while it runs.
    inputs: Vec<Arc<Tensor>>,
    /// The file has the optional `template` input.
    template_input: bool,
    /// ... and it is 9 wide: the scan memory follows the template row.
    memory_input: bool,
    state: Vec<f32>,
}

impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("name", &self.name)
            .field("global_dim", &self.global_dim)
            .field("state_dim", &self.state_dim)
            .finish()
    }
}

impl OnnxPolicy {
    /// Loads and checks the policy at `path` for an extractor giving `global_dim`-d global
    /// descriptors.
    pub fn load(path: impl AsRef<Path>, global_dim: usize) -> Result<Self, PolicyLoadError> {
        let path = path.as_ref();
        let p = path.display().to_string();
        let tract_err = |e: TractError| PolicyLoadError::Tract {
            path: p.clone(),
            msg: format!("{e:#}"),
        };
        let model = tract_onnx::onnx().model_for_path(path).map_err(tract_err)?;
        let Metadata {
            name,
            global_dim: g,
            state_dim: s,
            preferred,
            trained,
        } = parse_metadata(&metadata_props(&model), &p)?;
        if g != global_dim {
            return Err(PolicyLoadError::GlobalDim {
                path: p,
                policy: g,
                extractor: global_dim,
            });
        }
        let inputs = model.input_outlets().map_err(tract_err)?.to_vec();
        for (index, name) in contract::INPUTS.iter().enumerate() {
            let found = inputs
                .get(index)
                .map(|o| model.node(o.node).name.clone())
                .unwrap_or_else(|| "nothing".into());
            if found != *name {
                return Err(PolicyLoadError::Input {
                    path: p,
                    index,
                    name,
                    found,
                });
            }
        }
        let n_fixed = contract::INPUTS.len();
        let input_name = |i: usize| inputs.get(i).map(|o| model.node(o.node).name.clone());
        let template_input = input_name(n_fixed).as_deref() == Some(contract::IN_TEMPLATE);
        if inputs.len() != n_fixed + template_input as usize {
            return Err(PolicyLoadError::Input {
                path: p,
                index: n_fixed,
                name: "no further input (or \"template\")",
                found: format!(
                    "{} inputs, input {n_fixed} {:?}",
                    inputs.len(),
                    input_name(n_fixed).unwrap_or_default()
                ),
            });
        }
        let rows = trained.keypoints;
        let mut shapes: Vec<Vec<usize>> = vec![
            vec![1, rows, MATCH_FEATURE_DIM],
            vec![1, rows],
            vec![1, g],
            vec![1, g],
            vec![1, 1],
            vec![1, s],
        ];
        let template_row = crate::template::TEMPLATE_ROW;
        let with_memory = template_row + crate::scan_memory::MEMORY_ROW;
        let mut memory_input = false;
        if template_input {
            let f = model.input_fact(n_fixed).map_err(tract_err)?;
            let width = f
                .shape
                .concretize()
                .and_then(|d| d.get(1).and_then(|w| w.as_i64()));
            memory_input = width == Some(with_memory as i64);
            if !memory_input && width.is_some_and(|w| w != template_row as i64) {
                return Err(PolicyLoadError::Shape {
                    path: p,
                    name: contract::IN_TEMPLATE,
                    expected: format!("[1, {template_row}] or [1, {with_memory}]"),
                    got: format!("{:?}", f.shape),
                });
            }
            shapes.push(vec![
                1,
                if memory_input {
                    with_memory
                } else {
                    template_row
                },
            ]);
        }
        let mut model = model;
        for (i, shape) in shapes.iter().enumerate() {
            // The declared shape must agree with the contract (or be left symbolic).
            let f = model.input_fact(i).map_err(tract_err)?;
            if let Some(dims) = f.shape.concretize() {
                let dims: Vec<usize> = dims
                    .iter()
                    .filter_map(|d| d.as_i64().map(|v| v as usize))
                    .collect();
                if dims != *shape {
                    return Err(PolicyLoadError::Shape {
                        path: p,
                        name: contract::INPUTS
                            .get(i)
                            .copied()
                            .unwrap_or(contract::IN_TEMPLATE),
                        expected: format!("{shape:?}"),
                        got: format!("{dims:?}"),
                    });
                }
            }
            model = model
                .with_input_fact(i, f32::fact(shape).into())
                .map_err(tract_err)?;
        }
        let model = model.into_optimized().map_err(tract_err)?;
        let outs = model.output_outlets().map_err(tract_err)?.to_vec();
        let out_names = output_names(&model, &outs);
        let mut outputs = [0; 3];
        for (slot, (name, want)) in contract::OUTPUTS
            .iter()
            .zip([vec![1, 3], vec![1, 1], vec![1, s]])
            .enumerate()
        {
            let Some(ix) = out_names.iter().position(|n| n == name) else {
                return Err(PolicyLoadError::MissingOutput {
                    path: p,
                    name,
                    found: out_names,
                });
            };
            let fact = model.outlet_fact(outs[ix]).map_err(tract_err)?;
            let got = fact.shape.as_concrete().map(|d| d.to_vec());
            if got.as_deref() != Some(&want[..]) || fact.datum_type != f32::datum_type() {
                return Err(PolicyLoadError::Shape {
                    path: p,
                    name,
                    expected: format!("f32 {want:?}"),
                    got: format!("{:?} {:?}", fact.datum_type, fact.shape),
                });
            }
            outputs[slot] = ix;
        }
        let plan = model.into_runnable().map_err(tract_err)?;
        let plan = SimpleState::new(&plan).map_err(tract_err)?;
        let inputs = shapes
            .iter()
            .map(|sh| Tensor::zero::<f32>(sh).map(Arc::new))
            .collect::<TractResult<Vec<_>>>()
            .map_err(tract_err)?;
        Ok(OnnxPolicy {
            name,
            global_dim: g,
            state_dim: s,
            preferred,
            trained,
            rows,
            plan,
            outputs,
            inputs,
            template_input,
            memory_input,
            state: vec![0.0; s],
        })
    }

    /// The observation the policy at `path` was trained on, from its metadata alone
    /// (the graph is not built): what the extractor and matcher must be set to before the
    /// policy itself can be loaded.
    pub fn read_observation(path: impl AsRef<Path>) -> Result<TrainedObservation, PolicyLoadError> {
        let path = path.as_ref();
        let p = path.display().to_string();
        let proto =
            tract_onnx::onnx()
                .proto_model_for_path(path)
                .map_err(|e| PolicyLoadError::Tract {
                    path: p.clone(),
                    msg: format!("{e:#}"),
                })?;
        let props: Vec<(String, String)> = proto
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        Ok(parse_metadata(&props, &p)?.trained)
    }

    /// How the policy's observations were made in training (`kprl.keypoints`,
    /// `kprl.match_rule`, ...).
    pub fn trained_observation(&self) -> TrainedObservation {
        self.trained
    }

    pub fn global_dim(&self) -> usize {
        self.global_dim
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// The file takes the goal template search as its seventh input.
    pub fn template_input(&self) -> bool {
        self.template_input
    }

    /// That input also carries the scan memory.
    pub fn memory_input(&self) -> bool {
        self.memory_input
    }

    /// The recurrent state after the last step.
    pub fn state(&self) -> &[f32] {
        &self.state
    }
}

/// Overwrites input `t` with `src`. `t` is exclusive again once the last run's values are
/// reset; `make_mut` would copy only if tract still held it (the alloc test would see it).
fn fill(t: &mut Arc<Tensor>, src: &[f32]) -> Result<(), PolicyError> {
    let mut view = Arc::make_mut(t)
        .try_as_plain_ram_mut()
        .map_err(|_| PolicyError::Inference("policy input tensor is not in plain memory"))?;
    let dst = view
        .as_slice_mut::<f32>()
        .map_err(|_| PolicyError::Inference("policy input tensor is not f32"))?;
    if dst.len() != src.len() {
        return Err(PolicyError::Inference("policy input has the wrong size"));
    }
    dst.copy_from_slice(src);
    Ok(())
}

impl Policy for OnnxPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self) {
        self.state.iter_mut().for_each(|v| *v = 0.0);
    }

    fn preferred_action_selection(&self) -> ActionSelection {
        self.preferred
    }

    fn uses_template(&self) -> bool {
        self.template_input
    }

    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if input.g_obs.len() != self.global_dim || input.g_goal.len() != self.global_dim {
            return Err(PolicyError::Inference(
                "global descriptor size differs from the policy's",
            ));
        }
        // The loop matches at most K (this file's rows) pairs; rows past K are empty.
        let k = self.rows;
        fill(&mut self.inputs[0], input.matches.rows[..k].as_flattened())?;
        fill(&mut self.inputs[1], &input.matches.mask[..k])?;
        fill(&mut self.inputs[2], input.g_obs)?;
        fill(&mut self.inputs[3], input.g_goal)?;
        fill(&mut self.inputs[4], &[input.w_global])?;
        fill(&mut self.inputs[5], &self.state)?;
        if self.memory_input {
            let mut row = [0.0; crate::template::TEMPLATE_ROW + crate::scan_memory::MEMORY_ROW];
            let (t, m) = row.split_at_mut(crate::template::TEMPLATE_ROW);
            t.copy_from_slice(&input.template.row());
            m.copy_from_slice(&input.memory.row());
            fill(&mut self.inputs[6], &row)?;
        } else if self.template_input {
            fill(&mut self.inputs[6], &input.template.row())?;
        }
        let ran = {
            let _tract = crate::alloc_scope::TractScope::enter();
            let plan = &mut self.plan;
            self.inputs
                .iter()
                .enumerate()
                .try_for_each(|(i, t)| plan.set_input(i, t.clone().into_tvalue()))
                .and_then(|_| plan.exec())
        };
        // The loop's next stages are SSE code: see crate::simd.
        crate::simd::clear_upper_state();
        let r = match ran {
            Ok(()) => self.read_outputs(out),
            Err(_) => Err(PolicyError::Inference("tract run failed")),
        };
        // Drops this run's values (and tract's references to the inputs).
        let _tract = crate::alloc_scope::TractScope::enter();
        let _ = self.plan.reset_turn();
        r
    }
}

impl OnnxPolicy {
    /// Copies the outputs the state holds after `exec` into `out` and the recurrent state.
    fn read_outputs(&mut self, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        let (plan, outputs) = (&self.plan, &self.outputs);
        let get = |slot: usize| -> Result<&[f32], PolicyError> {
            plan.output(outputs[slot])
                .map_err(|_| PolicyError::Inference("policy output missing"))?
                .try_as_plain_ram()
                .and_then(|v| v.as_slice::<f32>())
                .map_err(|_| PolicyError::Inference("policy output is not f32"))
        };
        let (logits, value, state) = (get(0)?, get(1)?, get(2)?);
        out.logits.copy_from_slice(&logits[..3]);
        out.value = value[0];
        if !logits.iter().chain(state).all(|v| v.is_finite()) {
            return Err(PolicyError::NonFinite);
        }
        self.state.copy_from_slice(state);
        Ok(())
    }
}

/// What a policy file's metadata says, checked.
struct Metadata {
    name: String,
    global_dim: usize,
    state_dim: usize,
    preferred: ActionSelection,
    trained: TrainedObservation,
}

/// Parses and checks the contract metadata of the file at `p`.
fn parse_metadata(props: &[(String, String)], p: &str) -> Result<Metadata, PolicyLoadError> {
    let p = p.to_string();
    let meta = |key: &str| props.iter().find(|(k, _)| k == key).map(|(_, v)| v.clone());
    let version_1 = match meta(contract::META_CONTRACT) {
        Some(v) if v == contract::CONTRACT_VERSION => false,
        Some(v) if v == contract::CONTRACT_VERSION_1 => true,
        other => {
            return Err(PolicyLoadError::Metadata {
                path: p,
                key: contract::META_CONTRACT,
                msg: format!(
                    "{other:?}, this runtime reads {:?} and {:?} (is this an extractor file?)",
                    contract::CONTRACT_VERSION,
                    contract::CONTRACT_VERSION_1
                ),
            })
        }
    };
    let dim = |key: &'static str| -> Result<usize, PolicyLoadError> {
        let v = meta(key).ok_or_else(|| PolicyLoadError::Metadata {
            path: p.clone(),
            key,
            msg: "missing".into(),
        })?;
        v.trim().parse().map_err(|_| PolicyLoadError::Metadata {
            path: p.clone(),
            key,
            msg: format!("{v:?} is not an integer"),
        })
    };
    let g = dim(contract::META_GLOBAL_DIM)?;
    let s = dim(contract::META_STATE_DIM)?;

    let preferred = match meta(contract::META_ACTION_SELECTION).as_deref() {
        None | Some("sample") => ActionSelection::Sample,
        Some("greedy") => ActionSelection::Greedy,
        Some(other) => {
            return Err(PolicyLoadError::Metadata {
                path: p,
                key: contract::META_ACTION_SELECTION,
                msg: format!("{other:?}; allowed \"sample\" or \"greedy\""),
            })
        }
    };
    let mut trained = TrainedObservation::default();
    let bad = |key: &'static str, msg: String| PolicyLoadError::Metadata {
        path: p.clone(),
        key,
        msg,
    };
    trained.keypoints = match meta(contract::META_KEYPOINTS) {
        None if version_1 => PAPER_KEYPOINTS,
        None => return Err(bad(contract::META_KEYPOINTS, "missing".into())),
        Some(v) => match v.trim().parse::<usize>() {
            Ok(k) if version_1 && k != PAPER_KEYPOINTS => {
                return Err(bad(
                    contract::META_KEYPOINTS,
                    format!(
                        "{k} in a {} file, whose match input has {PAPER_KEYPOINTS} rows; \
                             retrain it for {} (kprl-train)",
                        contract::CONTRACT_VERSION_1,
                        contract::CONTRACT_VERSION
                    ),
                ))
            }
            Ok(k) if (1..=MAX_KEYPOINTS).contains(&k) => k,
            _ => {
                return Err(bad(
                    contract::META_KEYPOINTS,
                    format!("{v:?}; allowed an integer in 1..={MAX_KEYPOINTS}"),
                ))
            }
        },
    };
    trained.match_rule = if version_1 {
        let ratio = match meta(contract::META_MATCH_RATIO) {
            None => crate::features::DEFAULT_RATIO,
            Some(v) => match v.trim().parse::<f32>() {
                Ok(r) if r > 0.0 && r <= 1.0 => r,
                _ => {
                    return Err(bad(
                        contract::META_MATCH_RATIO,
                        format!("{v:?}; allowed a number in (0, 1]"),
                    ))
                }
            },
        };
        MatchRule::Ratio { ratio }
    } else {
        let kind = meta(contract::META_MATCH_RULE)
            .ok_or_else(|| bad(contract::META_MATCH_RULE, "missing".into()))?;
        let t = meta(contract::META_MATCH_THRESHOLD)
            .ok_or_else(|| bad(contract::META_MATCH_THRESHOLD, "missing".into()))?;
        let t = match t.trim().parse::<f32>() {
            Ok(t) if t > 0.0 && t <= 1.0 => t,
            _ => {
                return Err(bad(
                    contract::META_MATCH_THRESHOLD,
                    format!("{t:?}; allowed a number in (0, 1]"),
                ))
            }
        };
        MatchRule::from_parts(kind.trim(), t).ok_or_else(|| {
            bad(
                contract::META_MATCH_RULE,
                format!("{kind:?}; allowed \"cosine\" or \"ratio\""),
            )
        })?
    };
    if let Some(v) = meta(contract::META_COLOUR_HISTOGRAM) {
        trained.colour_histogram = match v.trim() {
            "true" => true,
            "false" => false,
            _ => {
                return Err(PolicyLoadError::Metadata {
                    path: p,
                    key: contract::META_COLOUR_HISTOGRAM,
                    msg: format!("{v:?}; allowed \"true\" or \"false\""),
                })
            }
        };
    }
    trained.template_score = match meta(contract::META_TEMPLATE_SCORE)
        .as_deref()
        .map(str::trim)
    {
        None | Some("ncc") => crate::template::TemplateScore::Ncc,
        Some("learned") => crate::template::TemplateScore::Learned,
        Some(other) => {
            return Err(PolicyLoadError::Metadata {
                path: p,
                key: contract::META_TEMPLATE_SCORE,
                msg: format!("{other:?}; allowed \"learned\" or \"ncc\""),
            })
        }
    };
    // Absent: off, as older files were trained.
    trained.scan_gate = match meta(contract::META_SCAN_GATE) {
        None => crate::scan_memory::OpenGate::default(),
        Some(v) => crate::scan_memory::OpenGate::from_meta(&v).ok_or_else(|| {
            PolicyLoadError::Metadata {
                path: p.clone(),
                key: contract::META_SCAN_GATE,
                msg: format!(
                    "{v:?}; allowed \"OPEN,STOP,EXTEND\": two metre values >= 0 and a step count"
                ),
            }
        })?,
    };
    Ok(Metadata {
        name: meta(contract::META_NAME).unwrap_or_else(|| "onnx-policy".into()),
        global_dim: g,
        state_dim: s,
        preferred,
        trained,
    })
}
