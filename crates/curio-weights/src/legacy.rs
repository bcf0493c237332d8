//! A reader for legacy (pre-1.6, not zip) PyTorch files that runs no pickle code.
//!
//! Layout (SPEC section 2): pickles of the magic number, the protocol version and a sys-info
//! dict; then the state dict, whose tensors are `torch._utils._rebuild_tensor_v2(storage, offset,
//! size, stride, ...)` with storages as persistent ids `('storage', torch.FloatStorage, KEY,
//! location, numel, ...)`; then a pickle of the storage keys; then, per key in that order, an
//! i64 little-endian element count and the raw little-endian data.
//!
//! Only a small pickle machine is implemented, and only an allow-list of globals is accepted:
//! `collections.OrderedDict`, the tensor-rebuild helpers and the storage types. Any other global
//! is refused with an error naming it.

use std::collections::HashMap;

use crate::WeightsError;

const MAGIC: &[u8] = &[0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

/// A tensor read from the file, contiguous and converted to f32.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Dtype {
    F32,
    F64,
    F16,
    I64,
    I32,
    U8,
}

impl Dtype {
    fn from_storage(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => Dtype::F32,
            "DoubleStorage" => Dtype::F64,
            "HalfStorage" => Dtype::F16,
            "LongStorage" => Dtype::I64,
            "IntStorage" => Dtype::I32,
            "ByteStorage" => Dtype::U8,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F16 => 2,
            Dtype::U8 => 1,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Value {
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
const MAX_DEPTH: usize = 32;

/// Containers nested in `v`, counted with `v` (a scalar is 0). Values on the stack never nest
/// deeper than [`MAX_DEPTH`], so this recursion is bounded.
fn depth(v: &Value) -> usize {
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
fn nest<'v>(items: impl IntoIterator<Item = &'v Value>) -> Result<(), WeightsError> {
    if items.into_iter().any(|v| depth(v) >= MAX_DEPTH) {
        return Err(bad(format!(
            "the pickle nests containers more than {MAX_DEPTH} deep; a state dict needs a few"
        )));
    }
    Ok(())
}

/// What copying memoised values may cost in all (a pickle can double a structure with every
/// memo fetch); the backbones' files need a few thousand.
const COPY_BUDGET: usize = 1 << 24;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
    /// Left of [`COPY_BUDGET`].
    budget: usize,
}

fn bad(msg: impl Into<String>) -> WeightsError {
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

    fn run(&mut self) -> Result<Value, WeightsError> {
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

fn pairs(items: Vec<Value>) -> Result<Vec<(Value, Value)>, WeightsError> {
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

fn as_int(v: Option<Value>) -> Result<i64, WeightsError> {
    match v {
        Some(Value::Int(i)) => Ok(i),
        other => Err(bad(format!("expected an integer, found {other:?}"))),
    }
}

/// A non-negative integer (a size, stride or offset); a negative one is an error, not a wrap.
fn as_index(v: Option<Value>) -> Result<usize, WeightsError> {
    let i = as_int(v)?;
    usize::try_from(i).map_err(|_| bad(format!("negative size, stride or offset {i}")))
}

fn as_ints(v: Option<Value>) -> Result<Vec<usize>, WeightsError> {
    match v {
        Some(Value::Tuple(items)) => items.into_iter().map(|i| as_index(Some(i))).collect(),
        other => Err(bad(format!(
            "expected a tuple of integers, found {other:?}"
        ))),
    }
}

fn storage_from_pid(pid: Value) -> Result<Value, WeightsError> {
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

/// Read every tensor of a legacy PyTorch state-dict file, by name, honouring strides;
/// `num_batches_tracked` entries are dropped.
pub fn read_legacy(bytes: &[u8]) -> Result<Vec<(String, RawTensor)>, WeightsError> {
    if bytes.starts_with(b"PK") {
        return Err(bad(
            "this is a zip-format PyTorch file, not the legacy format",
        ));
    }
    let mut m = Machine {
        data: bytes,
        pos: 0,
        stack: Vec::new(),
        memo: HashMap::new(),
        budget: COPY_BUDGET,
    };
    let next = |m: &mut Machine| -> Result<Value, WeightsError> {
        m.stack.clear();
        m.memo.clear();
        m.run()
    };
    let magic = next(&mut m)?;
    if magic != Value::BigInt(MAGIC.to_vec()) {
        return Err(bad("not a legacy PyTorch file (magic number differs)"));
    }
    let _protocol = next(&mut m)?;
    let _sys_info = next(&mut m)?;
    let state = next(&mut m)?;
    let keys = match next(&mut m)? {
        Value::List(k) => k,
        _ => return Err(bad("storage key list missing")),
    };
    // Raw storages, in key order.
    let mut storages: HashMap<String, (Dtype, &[u8])> = HashMap::new();
    let dtypes = collect_dtypes(&state);
    let mut pos = m.pos;
    for k in keys {
        let Value::Str(k) = k else {
            return Err(bad("storage key is not a string"));
        };
        let dtype = *dtypes
            .get(&k)
            .ok_or_else(|| bad(format!("storage {k} is not used by any tensor")))?;
        let n = bytes
            .get(pos..pos + 8)
            .ok_or_else(|| bad("truncated storage header"))?;
        let count = i64::from_le_bytes(n.try_into().expect("8 bytes"));
        let count = usize::try_from(count)
            .map_err(|_| bad(format!("storage {k} has a negative size {count}")))?;
        pos += 8;
        let len = count
            .checked_mul(dtype.size())
            .ok_or_else(|| bad("storage too large"))?;
        let data = pos
            .checked_add(len)
            .and_then(|end| bytes.get(pos..end))
            .ok_or_else(|| bad(format!("storage {k} is truncated")))?;
        pos += len;
        storages.insert(k, (dtype, data));
    }
    let Value::Dict(entries) = state else {
        return Err(bad("the state dict is not a dict"));
    };
    // Every entry checked and sized before any is gathered: many entries may view one storage,
    // so what all of them gather together is bounded, not just each.
    let mut views = Vec::new();
    let mut total = 0usize;
    for (name, t) in entries {
        let Value::Str(name) = name else {
            return Err(bad("state dict key is not a string"));
        };
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        let Value::Tensor {
            key,
            offset,
            size,
            stride,
            ..
        } = t
        else {
            return Err(bad(format!("state dict entry `{name}` is not a tensor")));
        };
        let n = size
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| bad(format!("`{name}` has an impossible size {size:?}")))?;
        total = total.saturating_add(n);
        if total > MAX_ELEMENTS {
            return Err(bad(format!(
                "`{name}` ({size:?}) takes the file past {MAX_ELEMENTS} elements in all; no backbone comes near that"
            )));
        }
        if !storages.contains_key(&key) {
            return Err(bad(format!("storage {key} of `{name}` missing")));
        }
        views.push((name, key, offset, size, stride));
    }
    let mut out = Vec::new();
    for (name, key, offset, size, stride) in views {
        let (dtype, data) = storages[&key];
        let t = gather(&name, dtype, data, offset, &size, &stride)?;
        out.push((name, t));
    }
    Ok(out)
}

fn collect_dtypes(v: &Value) -> HashMap<String, Dtype> {
    let mut out = HashMap::new();
    if let Value::Dict(entries) = v {
        for (_, t) in entries {
            if let Value::Tensor { key, dtype, .. } = t {
                out.insert(key.clone(), *dtype);
            }
        }
    }
    out
}

fn element(dtype: Dtype, data: &[u8], i: usize) -> Option<f32> {
    let s = dtype.size();
    let start = i.checked_mul(s)?;
    let b = data.get(start..start.checked_add(s)?)?;
    Some(match dtype {
        Dtype::F32 => f32::from_le_bytes(b.try_into().ok()?),
        Dtype::F64 => f64::from_le_bytes(b.try_into().ok()?) as f32,
        Dtype::F16 => half_to_f32(u16::from_le_bytes(b.try_into().ok()?)),
        Dtype::I64 => i64::from_le_bytes(b.try_into().ok()?) as f32,
        Dtype::I32 => i32::from_le_bytes(b.try_into().ok()?) as f32,
        Dtype::U8 => b[0] as f32,
    })
}

fn half_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if frac == 0 => sign,
        0 => {
            return f32::from_bits(sign)
                + (if sign != 0 { -1.0 } else { 1.0 }) * frac as f32 * 2f32.powi(-24)
        }
        31 => sign | 0x7f80_0000 | (frac << 13),
        e => sign | ((e + 112) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}

/// The elements all tensors of one file may hold together (1 GiB of f32); the backbones have a
/// few million.
const MAX_ELEMENTS: usize = 1 << 28;

fn gather(
    name: &str,
    dtype: Dtype,
    data: &[u8],
    offset: usize,
    size: &[usize],
    stride: &[usize],
) -> Result<RawTensor, WeightsError> {
    // Sized and bounded by the caller.
    let n: usize = size.iter().product();
    let past = || bad(format!("`{name}` reads past its storage"));
    // Allocate no more than the storage can fill (strides may repeat elements; the vector grows).
    let mut out = Vec::with_capacity(n.min(data.len() / dtype.size() + 1));
    let mut idx = vec![0usize; size.len()];
    for _ in 0..n {
        let at = idx
            .iter()
            .zip(stride)
            .try_fold(offset, |a, (i, s)| a.checked_add(i.checked_mul(*s)?))
            .ok_or_else(past)?;
        out.push(element(dtype, data, at).ok_or_else(past)?);
        for d in (0..size.len()).rev() {
            idx[d] += 1;
            if idx[d] < size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(RawTensor {
        shape: size.to_vec(),
        data: out,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn s(out: &mut Vec<u8>, text: &str) {
        out.push(b'X');
        out.extend((text.len() as u32).to_le_bytes());
        out.extend(text.as_bytes());
    }

    fn global(out: &mut Vec<u8>, module: &str, name: &str) {
        out.push(b'c');
        out.extend(format!("{module}\n{name}\n").as_bytes());
    }

    fn tuple_ints(out: &mut Vec<u8>, v: &[u8]) {
        out.push(b'(');
        for &x in v {
            out.extend([b'K', x]);
        }
        out.push(b't');
    }

    /// A tensor entry `name` over storage `key` of `ty`, with size and stride.
    pub(crate) fn tensor(
        out: &mut Vec<u8>,
        name: &str,
        ty: &str,
        key: &str,
        numel: u8,
        size: &[u8],
        stride: &[u8],
    ) {
        s(out, name);
        global(out, "torch._utils", "_rebuild_tensor_v2");
        out.push(b'(');
        out.push(b'(');
        s(out, "storage");
        global(out, "torch", ty);
        s(out, key);
        s(out, "cpu");
        out.extend([b'K', numel]);
        out.push(b'N');
        out.push(b't');
        out.push(b'Q');
        out.extend([b'K', 0]);
        tuple_ints(out, size);
        tuple_ints(out, stride);
        out.push(0x89);
        global(out, "collections", "OrderedDict");
        out.extend([b')', b'R', b't', b'R']);
    }

    pub(crate) fn file(body: impl Fn(&mut Vec<u8>)) -> Vec<u8> {
        let mut f = vec![0x80, 2, 0x8a, 10];
        f.extend(MAGIC);
        f.push(b'.');
        f.extend([0x80, 2, b'M', 0xe9, 0x03, b'.']);
        f.extend([0x80, 2, b'}', b'.']);
        f.extend([0x80, 2]);
        global(&mut f, "collections", "OrderedDict");
        f.extend([b')', b'R', b'q', 1, b'(']);
        body(&mut f);
        f.extend([b'u', b'.']);
        f.extend([0x80, 2, b']', b'(']);
        s(&mut f, "0");
        s(&mut f, "1");
        f.extend([b'e', b'.']);
        f.extend(6i64.to_le_bytes());
        for v in [0f32, 1.0, 2.0, 3.0, 4.0, 5.0] {
            f.extend(v.to_le_bytes());
        }
        f.extend(1i64.to_le_bytes());
        f.extend(7i64.to_le_bytes());
        f
    }

    #[test]
    fn reads_a_permuted_tensor_and_drops_num_batches_tracked() {
        let bytes = file(|f| {
            // Storage [0..6) viewed as 2 x 3 with strides (1, 2): column-major.
            tensor(f, "layer.weight", "FloatStorage", "0", 6, &[2, 3], &[1, 2]);
            tensor(f, "bn.num_batches_tracked", "LongStorage", "1", 1, &[], &[]);
        });
        let t = read_legacy(&bytes).unwrap();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].0, "layer.weight");
        assert_eq!(t[0].1.shape, vec![2, 3]);
        assert_eq!(t[0].1.data, vec![0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
    }

    #[test]
    fn refuses_any_other_global() {
        let bytes = file(|f| {
            s(f, "evil");
            global(f, "os", "system");
            s(f, "echo hi");
            f.extend([0x85, b'R']);
        });
        let e = read_legacy(&bytes).unwrap_err();
        assert!(
            matches!(&e, WeightsError::RefusedGlobal(g) if g == "os.system"),
            "{e}"
        );
        assert!(e.to_string().contains("os.system"));
        let e = read_legacy(b"PK\x03\x04rest").unwrap_err().to_string();
        assert!(e.contains("zip"), "{e}");
        let e = read_legacy(&[0x80, 2, b'K', 1, b'.'])
            .unwrap_err()
            .to_string();
        assert!(e.contains("magic"), "{e}");
    }

    /// Cases per parser in `cargo test` (docs/reliability.md); `cargo fuzz` runs for longer.
    pub(crate) const CASES: usize = 4000;

    #[test]
    fn mutated_files_are_errors_never_panics() {
        let base = file(|f| {
            tensor(f, "layer.weight", "FloatStorage", "0", 6, &[2, 3], &[1, 2]);
            tensor(f, "bn.num_batches_tracked", "LongStorage", "1", 1, &[], &[]);
        });
        let ran = curio_testkit::never_panics(7, &base, CASES, read_legacy).unwrap();
        assert_eq!(ran, CASES + CASES / 8);
        // Sizes, strides and offsets that would wrap or allocate are errors.
        for (size, stride) in [(&[255u8, 255][..], &[1u8, 1][..]), (&[2, 3], &[200, 200])] {
            let bytes = file(|f| {
                tensor(f, "w", "FloatStorage", "0", 6, size, stride);
                tensor(f, "n.num_batches_tracked", "LongStorage", "1", 1, &[], &[]);
            });
            let e = read_legacy(&bytes).unwrap_err().to_string();
            assert!(
                e.contains("past its storage") || e.contains("impossible size"),
                "{e}"
            );
        }
    }

    #[test]
    fn a_memo_bomb_is_refused() {
        // An empty list memoised, then fetched twice and appended into itself over and over:
        // each round doubles what a fetch copies.
        let mut f = vec![0x80, 2, 0x8a, 10];
        f.extend(MAGIC);
        f.push(b'.');
        f.extend([0x80, 2, b']', b'q', 0]);
        for _ in 0..64 {
            f.extend([b'h', 0, b'h', 0, b'(', b'e', b'a', b'q', 0]);
        }
        f.push(b'.');
        let e = read_legacy(&f).unwrap_err().to_string();
        assert!(e.contains("copies more values"), "{e}");
    }

    #[test]
    fn deep_nesting_is_refused_not_a_stack_overflow() {
        // 100,000 TUPLE1s around one integer: dropping it recursed once per level and aborted.
        let mut f = vec![0x80, 2, 0x8a, 10];
        f.extend(MAGIC);
        f.push(b'.');
        f.extend([0x80, 2, b'K', 1]);
        f.extend(std::iter::repeat_n(0x85, 100_000));
        f.push(b'.');
        let e = read_legacy(&f).unwrap_err().to_string();
        assert!(e.contains("nests containers more than 32 deep"), "{e}");
    }

    #[test]
    fn many_views_of_one_storage_are_bounded_in_all() {
        // Seventeen 255^3 views (stride 0) of one element: each under the per-file limit,
        // together past it; refused before anything is gathered.
        let bytes = file(|f| {
            for i in 0..17 {
                tensor(
                    f,
                    &format!("w{i}"),
                    "FloatStorage",
                    "0",
                    6,
                    &[255, 255, 255],
                    &[0, 0, 0],
                );
            }
            tensor(f, "n.num_batches_tracked", "LongStorage", "1", 1, &[], &[]);
        });
        let e = read_legacy(&bytes).unwrap_err().to_string();
        assert!(e.contains("`w16`") && e.contains("elements in all"), "{e}");
    }
}
