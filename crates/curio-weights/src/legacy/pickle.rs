//! A small pickle machine: the opcodes a `torch.save` state dict uses, an allow-list of
//! globals, and bounds on nesting and copying, so that no file runs code or allocates without
//! limit.

use std::collections::HashMap;

use super::Dtype;
use crate::WeightsError;

#[derive(Debug, Clone, PartialEq)]
pub(super) enum Value {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    Storage {
        dtype: Dtype,
        key: String,
    },
    Tensor {
        key: String,
        dtype: Dtype,
        offset: usize,
        size: Vec<usize>,
        stride: Vec<usize>,
    },
}

impl Value {
    /// Values and bytes it holds, counted once each: the cost of cloning it.
    fn weight(&self) -> usize {
        match self {
            Value::Tuple(v) | Value::List(v) => 1 + v.iter().map(Value::weight).sum::<usize>(),
            Value::Dict(v) => {
                1 + v
                    .iter()
                    .map(|(k, x)| k.weight() + x.weight())
                    .sum::<usize>()
            }
            Value::Str(s) => 1 + s.len(),
            Value::Bytes(b) | Value::BigInt(b) => 1 + b.len(),
            _ => 1,
        }
    }
}

/// How deeply containers may nest: a state dict needs four levels; far deeper nesting would
/// overflow the stack when the value is dropped.
pub(super) const MAX_DEPTH: usize = 32;

/// Containers nested in `v`, counted with `v` (a scalar is 0). Values on the stack never nest
/// deeper than [`MAX_DEPTH`], so this recursion is bounded.
pub(super) fn depth(v: &Value) -> usize {
    match v {
        Value::Tuple(x) | Value::List(x) => 1 + x.iter().map(depth).max().unwrap_or(0),
        Value::Dict(x) => {
            1 + x
                .iter()
                .map(|(k, v)| depth(k).max(depth(v)))
                .max()
                .unwrap_or(0)
        }
        _ => 0,
    }
}

/// Refuse putting `items` into a container when it would nest deeper than [`MAX_DEPTH`].
pub(super) fn nest<'v>(items: impl IntoIterator<Item = &'v Value>) -> Result<(), WeightsError> {
    if items.into_iter().any(|v| depth(v) >= MAX_DEPTH) {
        return Err(bad(format!(
            "the pickle nests containers more than {MAX_DEPTH} deep; a state dict needs a few"
        )));
    }
    Ok(())
}

/// What copying memoised values may cost in all (a pickle can double a structure with every
/// memo fetch); the backbones' files need a few thousand.
pub(super) const COPY_BUDGET: usize = 1 << 24;

pub(super) struct Machine<'a> {
    pub(super) data: &'a [u8],
    pub(super) pos: usize,
    pub(super) stack: Vec<Value>,
    pub(super) memo: HashMap<u32, Value>,
    /// Left of [`COPY_BUDGET`].
    pub(super) budget: usize,
}

pub(super) fn bad(msg: impl Into<String>) -> WeightsError {
    WeightsError::Format(msg.into())
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WeightsError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| bad("truncated pickle"))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, WeightsError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, WeightsError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, WeightsError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn line(&mut self) -> Result<String, WeightsError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| bad("unterminated text opcode"))?;
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }
    /// A copy of `v`, paid for from the copy budget.
    fn copy(&mut self, v: &Value) -> Result<Value, WeightsError> {
        self.budget = self
            .budget
            .checked_sub(v.weight())
            .ok_or_else(|| bad("the pickle copies more values than a state dict can hold"))?;
        Ok(v.clone())
    }
    fn pop(&mut self) -> Result<Value, WeightsError> {
        self.stack
            .pop()
            .ok_or_else(|| bad("pickle stack underflow"))
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>, WeightsError> {
        let at = self
            .stack
            .iter()
            .rposition(|v| *v == Value::Mark)
            .ok_or_else(|| bad("MARK not found"))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }
    fn top(&mut self) -> Result<&mut Value, WeightsError> {
        self.stack
            .last_mut()
            .ok_or_else(|| bad("pickle stack underflow"))
    }

    fn global(module: String, name: String) -> Result<Value, WeightsError> {
        let ok = matches!(
            (module.as_str(), name.as_str()),
            ("collections", "OrderedDict")
                | ("torch._utils", "_rebuild_tensor_v2")
                | ("torch._utils", "_rebuild_tensor")
                | ("torch._utils", "_rebuild_parameter")
        ) || (module == "torch" && Dtype::from_storage(&name).is_some());
        if ok {
            Ok(Value::Global(module, name))
        } else {
            Err(WeightsError::RefusedGlobal(format!("{module}.{name}")))
        }
    }

    fn reduce(func: Value, args: Value) -> Result<Value, WeightsError> {
        let Value::Global(m, n) = func else {
            return Err(bad("REDUCE on a non-callable"));
        };
        let Value::Tuple(args) = args else {
            return Err(bad("REDUCE arguments are not a tuple"));
        };
        match (m.as_str(), n.as_str()) {
            ("collections", "OrderedDict") => Ok(Value::Dict(Vec::new())),
            ("torch._utils", "_rebuild_parameter") => args
                .into_iter()
                .next()
                .ok_or_else(|| bad("empty _rebuild_parameter")),
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                let mut it = args.into_iter();
                let Some(Value::Storage { dtype, key }) = it.next() else {
                    return Err(bad("tensor without storage"));
                };
                let offset = as_index(it.next())?;
                let size = as_ints(it.next())?;
                let stride = as_ints(it.next())?;
                if size.len() != stride.len() {
                    return Err(bad("tensor size and stride differ in rank"));
                }
                Ok(Value::Tensor {
                    key,
                    dtype,
                    offset,
                    size,
                    stride,
                })
            }
            _ => Err(WeightsError::RefusedGlobal(format!("{m}.{n}"))),
        }
    }

    pub(super) fn run(&mut self) -> Result<Value, WeightsError> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?;
                }
                0x95 => {
                    self.take(8)?;
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Value::Mark),
                b'}' => self.stack.push(Value::Dict(Vec::new())),
                b']' => self.stack.push(Value::List(Vec::new())),
                b')' => self.stack.push(Value::Tuple(Vec::new())),
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'K' => {
                    let v = self.u8()? as i64;
                    self.stack.push(Value::Int(v))
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.stack.push(Value::Int(v))
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.stack.push(Value::Int(v))
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    // Little-endian two's complement; longer values (the magic number) stay bytes.
                    if n > 8 {
                        self.stack.push(Value::BigInt(b.to_vec()));
                    } else {
                        let mut v: i64 = 0;
                        for (i, &x) in b.iter().enumerate() {
                            v |= (x as i64) << (8 * i);
                        }
                        if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                            v -= 1i64 << (8 * n);
                        }
                        self.stack.push(Value::Int(v))
                    }
                }
                b'I' => {
                    let l = self.line()?;
                    let v = match l.as_str() {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        s => Value::Int(s.parse().map_err(|_| bad(format!("bad INT `{s}`")))?),
                    };
                    self.stack.push(v)
                }
                b'L' => {
                    let l = self.line()?;
                    let v = l
                        .trim_end_matches('L')
                        .parse()
                        .map_err(|_| bad(format!("bad LONG `{l}`")))?;
                    self.stack.push(Value::Int(v))
                }
                b'G' => {
                    let b = self.take(8)?;
                    self.stack
                        .push(Value::Float(f64::from_be_bytes(b.try_into().unwrap())))
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let s = String::from_utf8(self.take(n)?.to_vec())
                        .map_err(|_| bad("invalid UTF-8"))?;
                    self.stack.push(Value::Str(s))
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = String::from_utf8(self.take(n)?.to_vec())
                        .map_err(|_| bad("invalid UTF-8"))?;
                    self.stack.push(Value::Str(s))
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack
                        .push(Value::Str(String::from_utf8_lossy(&b).into_owned()))
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack
                        .push(Value::Str(String::from_utf8_lossy(&b).into_owned()))
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Value::Bytes(b))
                }
                b'q' => {
                    let k = self.u8()? as u32;
                    let top = self.pop()?;
                    let v = self.copy(&top)?;
                    self.stack.push(top);
                    self.memo.insert(k, v);
                }
                b'r' => {
                    let k = self.u32()?;
                    let top = self.pop()?;
                    let v = self.copy(&top)?;
                    self.stack.push(top);
                    self.memo.insert(k, v);
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    let top = self.pop()?;
                    let v = self.copy(&top)?;
                    self.stack.push(top);
                    self.memo.insert(k, v);
                }
                b'h' | b'j' => {
                    let k = if op == b'h' {
                        self.u8()? as u32
                    } else {
                        self.u32()?
                    };
                    let m = self
                        .memo
                        .remove(&k)
                        .ok_or_else(|| bad(format!("memo {k} missing")))?;
                    let v = self.copy(&m);
                    self.memo.insert(k, m);
                    self.stack.push(v?)
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.stack.push(Self::global(module, name)?)
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Self::global(m, n)?),
                        _ => return Err(bad("STACK_GLOBAL needs two strings")),
                    }
                }
                b't' => {
                    let items = self.pop_mark()?;
                    nest(&items)?;
                    self.stack.push(Value::Tuple(items))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(bad("pickle stack underflow"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    nest(&items)?;
                    self.stack.push(Value::Tuple(items))
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    nest(&items)?;
                    self.stack.push(Value::List(items))
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    nest(&items)?;
                    self.stack.push(Value::Dict(pairs(items)?))
                }
                b'a' => {
                    let v = self.pop()?;
                    nest([&v])?;
                    match self.top()? {
                        Value::List(l) => l.push(v),
                        _ => return Err(bad("APPEND to a non-list")),
                    }
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    nest(&items)?;
                    match self.top()? {
                        Value::List(l) => l.extend(items),
                        _ => return Err(bad("APPENDS to a non-list")),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    nest([&k, &v])?;
                    match self.top()? {
                        Value::Dict(d) => d.push((k, v)),
                        _ => return Err(bad("SETITEM on a non-dict")),
                    }
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    nest(&items)?;
                    let p = pairs(items)?;
                    match self.top()? {
                        Value::Dict(d) => d.extend(p),
                        _ => return Err(bad("SETITEMS on a non-dict")),
                    }
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    self.stack.push(Self::reduce(func, args)?)
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.stack.push(Self::reduce(cls, args)?)
                }
                b'b' => {
                    // State of an OrderedDict (its `_metadata`): not needed.
                    self.pop()?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.stack.push(storage_from_pid(pid)?)
                }
                other => {
                    return Err(bad(format!(
                        "unsupported pickle opcode {other:#04x} at byte {}",
                        self.pos - 1
                    )))
                }
            }
        }
    }
}

pub(super) fn pairs(items: Vec<Value>) -> Result<Vec<(Value, Value)>, WeightsError> {
    if !items.len().is_multiple_of(2) {
        return Err(bad("odd number of dict items"));
    }
    let mut it = items.into_iter();
    let mut out = Vec::new();
    while let (Some(k), Some(v)) = (it.next(), it.next()) {
        out.push((k, v));
    }
    Ok(out)
}

pub(super) fn as_int(v: Option<Value>) -> Result<i64, WeightsError> {
    match v {
        Some(Value::Int(i)) => Ok(i),
        other => Err(bad(format!("expected an integer, found {other:?}"))),
    }
}

/// A non-negative integer (a size, stride or offset); a negative one is an error, not a wrap.
pub(super) fn as_index(v: Option<Value>) -> Result<usize, WeightsError> {
    let i = as_int(v)?;
    usize::try_from(i).map_err(|_| bad(format!("negative size, stride or offset {i}")))
}

pub(super) fn as_ints(v: Option<Value>) -> Result<Vec<usize>, WeightsError> {
    match v {
        Some(Value::Tuple(items)) => items.into_iter().map(|i| as_index(Some(i))).collect(),
        other => Err(bad(format!(
            "expected a tuple of integers, found {other:?}"
        ))),
    }
}

pub(super) fn storage_from_pid(pid: Value) -> Result<Value, WeightsError> {
    let Value::Tuple(items) = pid else {
        return Err(bad("persistent id is not a tuple"));
    };
    match items.as_slice() {
        [Value::Str(kind), Value::Global(_, ty), Value::Str(key), ..] if kind == "storage" => {
            let dtype = Dtype::from_storage(ty)
                .ok_or_else(|| WeightsError::RefusedGlobal(format!("torch.{ty}")))?;
            Ok(Value::Storage {
                dtype,
                key: key.clone(),
            })
        }
        _ => Err(bad("persistent id is not ('storage', type, key, ...)")),
    }
}
