//! A minimal pickle reader for PyTorch state dicts.
//!
//! `torch.save(model.state_dict())` writes `archive/data.pkl` (pickle protocol 2) that builds an
//! `OrderedDict` of `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` calls,
//! where `storage` is a persistent id `('storage', torch.FloatStorage, key, device, numel)`
//! pointing at `archive/data/<key>`. This VM implements exactly the opcodes such files use and
//! turns those two calls into [`Value::Dict`] and [`Value::Tensor`]; any other callable becomes
//! an opaque [`Value::Object`]. Unknown opcodes are an error, never silently skipped.

use std::collections::HashMap;

use crate::ModelsError;

/// A tensor reference found in the pickle: where its bytes are and how to view them.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    /// `FloatStorage`, `LongStorage`, ...
    pub storage_type: String,
    /// File name under `archive/data/`.
    pub key: String,
    /// Number of elements in the storage.
    pub numel: usize,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    PersistentId(Box<Value>),
    Tensor(TensorRef),
    /// Result of calling an unknown global: kept for shape, not interpreted.
    Object(String),
    Mark,
}

impl Value {
    fn as_usize(&self) -> Option<usize> {
        match self {
            Value::Int(i) if *i >= 0 => Some(*i as usize),
            _ => None,
        }
    }
    fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    fn usize_tuple(&self) -> Option<Vec<usize>> {
        match self {
            Value::Tuple(v) => v.iter().map(Value::as_usize).collect(),
            _ => None,
        }
    }
}

fn bad(msg: impl Into<String>) -> ModelsError {
    ModelsError::Pickle(msg.into())
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ModelsError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| bad(format!("truncated at byte {}", self.pos)))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, ModelsError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, ModelsError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, ModelsError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn line(&mut self) -> Result<String, ModelsError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| bad("unterminated GLOBAL line"))?;
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }
    fn utf8(&mut self, n: usize) -> Result<String, ModelsError> {
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| bad("invalid UTF-8 string"))
    }
}

/// Builds the value a `REDUCE` of `func(*args)` produces.
fn reduce(func: Value, args: Value) -> Result<Value, ModelsError> {
    let Value::Global(module, name) = &func else {
        return Err(bad(format!("REDUCE on a non-callable {func:?}")));
    };
    match (module.as_str(), name.as_str()) {
        ("collections", "OrderedDict") => Ok(Value::Dict(Vec::new())),
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
            let Value::Tuple(a) = args else {
                return Err(bad("_rebuild_tensor_v2 without an argument tuple"));
            };
            if a.len() < 4 {
                return Err(bad("_rebuild_tensor_v2 with fewer than 4 arguments"));
            }
            let Value::PersistentId(pid) = &a[0] else {
                return Err(bad("_rebuild_tensor_v2: storage is not a persistent id"));
            };
            let Value::Tuple(p) = pid.as_ref() else {
                return Err(bad("storage persistent id is not a tuple"));
            };
            if p.len() < 5 || p[0].as_str() != Some("storage") {
                return Err(bad(format!("unexpected storage id {p:?}")));
            }
            let storage_type = match &p[1] {
                Value::Global(_, n) => n.clone(),
                other => return Err(bad(format!("storage type {other:?}"))),
            };
            let key = p[2].as_str().ok_or_else(|| bad("storage key"))?.to_string();
            let numel = p[4].as_usize().ok_or_else(|| bad("storage numel"))?;
            Ok(Value::Tensor(TensorRef {
                storage_type,
                key,
                numel,
                offset: a[1].as_usize().ok_or_else(|| bad("tensor offset"))?,
                size: a[2].usize_tuple().ok_or_else(|| bad("tensor size"))?,
                stride: a[3].usize_tuple().ok_or_else(|| bad("tensor stride"))?,
            }))
        }
        _ => Ok(Value::Object(format!("{module}.{name}"))),
    }
}

/// Runs the pickle program in `data` and returns the value it leaves.
pub fn load(data: &[u8]) -> Result<Value, ModelsError> {
    let mut r = Reader { data, pos: 0 };
    let mut stack: Vec<Value> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    let pop = |stack: &mut Vec<Value>| stack.pop().ok_or_else(|| bad("stack underflow"));
    let pop_mark = |stack: &mut Vec<Value>| -> Result<Vec<Value>, ModelsError> {
        let m = stack
            .iter()
            .rposition(|v| matches!(v, Value::Mark))
            .ok_or_else(|| bad("no MARK on the stack"))?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let at = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                let proto = r.u8()?;
                if proto > 5 {
                    return Err(bad(format!("pickle protocol {proto} not supported")));
                }
            }
            0x95 => {
                r.take(8)?; // FRAME: length only
            }
            b'.' => return pop(&mut stack),
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Value::Global(module, name));
            }
            b'(' => stack.push(Value::Mark),
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'K' => {
                let v = r.u8()?;
                stack.push(Value::Int(v as i64));
            }
            b'M' => {
                let v = r.u16()?;
                stack.push(Value::Int(v as i64));
            }
            b'J' => {
                let v = r.u32()? as i32;
                stack.push(Value::Int(v as i64));
            }
            0x8a => {
                let n = r.u8()? as usize;
                let b = r.take(n)?;
                if n > 8 {
                    return Err(bad("LONG1 wider than 64 bits"));
                }
                let mut buf = [0u8; 8];
                buf[..n].copy_from_slice(b);
                if n > 0 && b[n - 1] & 0x80 != 0 {
                    buf[n..].fill(0xff);
                }
                stack.push(Value::Int(i64::from_le_bytes(buf)));
            }
            b'G' => {
                let b = r.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                stack.push(Value::Float(f64::from_be_bytes(a)));
            }
            b'X' => {
                let n = r.u32()? as usize;
                let s = r.utf8(n)?;
                stack.push(Value::Str(s));
            }
            0x8c => {
                let n = r.u8()? as usize;
                let s = r.utf8(n)?;
                stack.push(Value::Str(s));
            }
            b'T' => {
                let n = r.u32()? as usize;
                let s = String::from_utf8_lossy(r.take(n)?).into_owned();
                stack.push(Value::Str(s));
            }
            b'U' => {
                let n = r.u8()? as usize;
                let s = String::from_utf8_lossy(r.take(n)?).into_owned();
                stack.push(Value::Str(s));
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(bad("stack underflow in TUPLEn"));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(Value::PersistentId(Box::new(pid)));
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let func = pop(&mut stack)?;
                stack.push(reduce(func, args)?);
            }
            b'b' => {
                // BUILD: state (e.g. the state dict's `_metadata`) is not needed.
                pop(&mut stack)?;
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::Dict(d)) => d.push((k, v)),
                    _ => return Err(bad("SETITEM on a non-dict")),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack)?;
                if items.len() % 2 != 0 {
                    return Err(bad("SETITEMS with an odd item count"));
                }
                let Some(Value::Dict(d)) = stack.last_mut() else {
                    return Err(bad("SETITEMS on a non-dict"));
                };
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.push(v),
                    _ => return Err(bad("APPEND on a non-list")),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => return Err(bad("APPENDS on a non-list")),
                }
            }
            b'q' | b'r' | 0x94 => {
                let idx = match op {
                    b'q' => r.u8()? as u32,
                    b'r' => r.u32()?,
                    _ => memo.len() as u32,
                };
                let top = stack.last().ok_or_else(|| bad("PUT on an empty stack"))?;
                memo.insert(idx, top.clone());
            }
            b'h' | b'j' => {
                let idx = if op == b'h' { r.u8()? as u32 } else { r.u32()? };
                let v = memo
                    .get(&idx)
                    .ok_or_else(|| bad(format!("GET of unknown memo {idx}")))?;
                stack.push(v.clone());
            }
            _ => {
                return Err(bad(format!(
                    "unsupported pickle opcode 0x{op:02x} at byte {at}"
                )))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_an_ordered_dict_of_tensors() {
        // Hand-assembled like torch.save: OrderedDict() + one tensor entry + SETITEMS.
        let mut p = vec![0x80, 2];
        p.extend(b"ccollections\nOrderedDict\nq\x00)Rq\x01(");
        p.push(b'X');
        p.extend(3u32.to_le_bytes());
        p.extend(b"w.b");
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        p.push(0x8c);
        p.push(7);
        p.extend(b"storage");
        p.extend(b"ctorch\nFloatStorage\n");
        p.push(0x8c);
        p.push(1);
        p.extend(b"0");
        p.push(0x8c);
        p.push(3);
        p.extend(b"cpu");
        p.extend(b"K\x06tQK\x00K\x02K\x03\x86K\x03K\x01\x86\x89h\x00)RtRu.");
        let v = load(&p).unwrap();
        let Value::Dict(d) = v else { panic!("{v:?}") };
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].0, Value::Str("w.b".into()));
        let Value::Tensor(t) = &d[0].1 else {
            panic!("{:?}", d[0].1)
        };
        assert_eq!(t.storage_type, "FloatStorage");
        assert_eq!(t.key, "0");
        assert_eq!(t.size, vec![2, 3]);
        assert_eq!(t.stride, vec![3, 1]);
    }

    #[test]
    fn unknown_opcode_is_an_error() {
        assert!(load(&[0x80, 2, 0xff]).is_err());
    }
}
