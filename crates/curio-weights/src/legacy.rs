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

mod pickle;

use pickle::{bad, Machine, Value, COPY_BUDGET};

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
