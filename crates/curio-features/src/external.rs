//! Features made elsewhere (`[backbone] kind = "precomputed"`): a file that any program can
//! write, safetensors or NumPy `.npz`, with
//!
//! - `features`: (N, dim) float32 (float64 is converted);
//! - `labels`: N integers, each an index into `classes`;
//! - `instance`: N integers, the training instance of each row, -1 for a test row;
//! - `classes`: the class names (in `.npz` an array of strings; in safetensors the metadata
//!   entry `classes`, a JSON list of strings);
//! - optionally `paths`: the image of each row, absolute or relative to the file's folder
//!   (`.npz`: an array of strings; safetensors: the metadata entry `paths`, a JSON list).
//!
//! [`from_arrays`] checks the arrays and turns them into a [`FeatureFile`] (the same check
//! serves Python's dict of NumPy arrays); [`read`] and [`write`] are the file's two sides.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::Read;
use std::path::Path;

use ndarray::Array2;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::{file_err, FeatureError, FeatureFile, FeatureMeta, FORMAT_VERSION};

/// The backbone kind of features made elsewhere, as configs and feature files name it.
pub const PRECOMPUTED: &str = "precomputed";

/// The arrays of a features file, as a program hands them over.
#[derive(Debug, Clone, PartialEq)]
pub struct Arrays {
    /// (N, dim) features.
    pub features: Array2<f32>,
    /// Class index of each row.
    pub labels: Vec<i64>,
    /// Training instance of each row, -1 for a test row.
    pub instance: Vec<i64>,
    /// The class names.
    pub classes: Vec<String>,
    /// The image of each row, when known.
    pub paths: Option<Vec<String>>,
}

/// Check `a` (lengths, names, labels, instances, finite values), naming `origin`; the class of
/// each training instance id and its first row, by id.
fn check(a: &Arrays, origin: &Path) -> Result<BTreeMap<i64, (i64, usize)>, FeatureError> {
    let bad = |m: String| Err(file_err(origin, m));
    let (n, dim) = a.features.dim();
    for (what, len) in [("labels", a.labels.len()), ("instance", a.instance.len())]
        .into_iter()
        .chain(a.paths.as_ref().map(|p| ("paths", p.len())))
    {
        if len != n {
            return bad(format!(
                "`features` has {n} rows but `{what}` has {len} entries: the arrays must agree in length"
            ));
        }
    }
    if n == 0 || dim == 0 {
        return bad(format!("`features` is {n} x {dim}: no features"));
    }
    if a.classes.is_empty() {
        return bad("`classes` is empty: name every class that a label indexes".into());
    }
    let mut seen = BTreeSet::new();
    if let Some(c) = a.classes.iter().find(|c| !seen.insert(c.as_str())) {
        return bad(format!("`classes` lists {c:?} twice"));
    }
    if let Some((r, l)) = a
        .labels
        .iter()
        .enumerate()
        .find(|(_, &l)| l < 0 || l as usize >= a.classes.len())
    {
        return bad(format!(
            "label {l} (row {r}) has no class name: `classes` lists {} names, for labels 0 to {}",
            a.classes.len(),
            a.classes.len() - 1
        ));
    }
    if let Some((r, i)) = a.instance.iter().enumerate().find(|(_, &i)| i < -1) {
        return bad(format!(
            "instance {i} (row {r}): an instance is an id >= 0, or -1 for a test row"
        ));
    }
    if let Some((r, _)) = a
        .features
        .rows()
        .into_iter()
        .enumerate()
        .find(|(_, row)| row.iter().any(|v| !v.is_finite()))
    {
        return bad(format!(
            "row {r} of `features` is not finite (NaN or infinity)"
        ));
    }
    // Dense instance numbers in the order of their ids, each of one class.
    let mut class_of: BTreeMap<i64, (i64, usize)> = BTreeMap::new();
    for (r, (&i, &l)) in a.instance.iter().zip(&a.labels).enumerate() {
        if i < 0 {
            continue;
        }
        let (class, first) = *class_of.entry(i).or_insert((l, r));
        if class != l {
            return bad(format!(
                "instance {i} has rows of two classes: row {first} is {:?}, row {r} is {:?}",
                a.classes[class as usize], a.classes[l as usize]
            ));
        }
    }
    if class_of.is_empty() {
        return bad("every row is a test row (instance -1): there is nothing to learn".into());
    }
    if !a.instance.contains(&-1) {
        return bad("no test row (instance -1): the protocol measures accuracy on them".into());
    }
    Ok(class_of)
}

/// Check `arrays` (from `origin`, a file or a description for messages) and group them as a
/// [`FeatureFile`]: instances numbered in the order of their ids, named `instance ID`; the
/// content's sha256 recorded as the file's weights and inputs, so runs on other numbers never
/// share a fingerprint.
pub fn from_arrays(a: Arrays, origin: &Path) -> Result<FeatureFile, FeatureError> {
    let class_of = check(&a, origin)?;
    let (n, dim) = a.features.dim();
    let dense: HashMap<i64, i64> = class_of
        .keys()
        .enumerate()
        .map(|(k, &id)| (id, k as i64))
        .collect();
    let instance: Vec<i64> = a
        .instance
        .iter()
        .map(|i| if *i < 0 { -1 } else { dense[i] })
        .collect();
    let digest = content_sha256(&a);
    let dir = origin.parent().unwrap_or(Path::new(""));
    let sources = match &a.paths {
        Some(p) => p
            .iter()
            .map(|s| {
                let path = Path::new(s);
                if path.is_absolute() || dir.as_os_str().is_empty() {
                    s.clone()
                } else {
                    dir.join(path).display().to_string()
                }
            })
            .collect(),
        None => (0..n)
            .map(|r| format!("{}#{r}", origin.display()))
            .collect(),
    };
    let meta = FeatureMeta {
        version: FORMAT_VERSION,
        curio_version: env!("CARGO_PKG_VERSION").into(),
        backbone: PRECOMPUTED.into(),
        weight_sha256: digest.clone(),
        preprocessing: curio_core::Preprocessing {
            input_size: 0,
            resize_shorter: None,
            mean: [0.0; 3],
            std: [1.0; 3],
            scale: 1.0,
        },
        image_size: 0,
        dim,
        dataset: origin
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| PRECOMPUTED.into()),
        split: "the file's instance array (-1: test)".into(),
        classes: a.classes.clone(),
        instances: class_of.keys().map(|id| format!("instance {id}")).collect(),
        sources,
        skipped: Vec::new(),
        not_images: Vec::new(),
        inputs_sha256: digest,
    };
    Ok(FeatureFile {
        meta,
        features: a.features.as_standard_layout().into_owned(),
        labels: a.labels.iter().map(|&l| l as u32).collect(),
        instance,
    })
}

/// sha256 of every array and name, in a fixed order.
fn content_sha256(a: &Arrays) -> String {
    let mut bytes = Vec::with_capacity(a.features.len() * 4 + a.labels.len() * 16);
    bytes.extend((a.features.nrows() as u64).to_le_bytes());
    bytes.extend((a.features.ncols() as u64).to_le_bytes());
    bytes.extend(a.features.iter().flat_map(|v| v.to_le_bytes()));
    bytes.extend(a.labels.iter().flat_map(|v| v.to_le_bytes()));
    bytes.extend(a.instance.iter().flat_map(|v| v.to_le_bytes()));
    bytes.extend(serde_json::to_vec(&(&a.classes, &a.paths)).expect("names serialise"));
    curio_core::sha256_hex(&bytes)
}

/// Read a features file made elsewhere (`.npz`, else safetensors) and check it; a file made
/// by `curio extract` (with its JSON sidecar) is read as [`crate::load`] reads it.
pub fn read(path: &Path) -> Result<FeatureFile, FeatureError> {
    // A file of `curio extract` (its sidecar beside it) is read as such.
    if crate::sidecar(path).is_file() && path.extension().is_some_and(|e| e == "safetensors") {
        return crate::load(path);
    }
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e))?;
    let arrays = if bytes.starts_with(b"PK") {
        read_npz(path, &bytes)?
    } else {
        read_safetensors(path, &bytes)?
    };
    from_arrays(arrays, path)
}

/// Write `arrays` as a safetensors features file (atomically), after the checks of
/// [`from_arrays`].
pub fn write(arrays: &Arrays, path: &Path) -> Result<(), FeatureError> {
    check(arrays, path)?;
    let f = arrays.features.as_standard_layout();
    let fb: Vec<u8> = f.iter().flat_map(|v| v.to_le_bytes()).collect();
    let lb: Vec<u8> = arrays.labels.iter().flat_map(|v| v.to_le_bytes()).collect();
    let ib: Vec<u8> = arrays
        .instance
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let n = arrays.labels.len();
    fn view<'d>(
        path: &Path,
        dtype: Dtype,
        shape: Vec<usize>,
        data: &'d [u8],
    ) -> Result<TensorView<'d>, FeatureError> {
        TensorView::new(dtype, shape, data).map_err(|e| file_err(path, e))
    }
    let tensors = vec![
        (
            "features".to_string(),
            view(path, Dtype::F32, vec![n, f.ncols()], &fb)?,
        ),
        ("labels".to_string(), view(path, Dtype::I64, vec![n], &lb)?),
        (
            "instance".to_string(),
            view(path, Dtype::I64, vec![n], &ib)?,
        ),
    ];
    let mut meta = HashMap::from([(
        "classes".to_string(),
        serde_json::to_string(&arrays.classes).expect("names serialise"),
    )]);
    if let Some(p) = &arrays.paths {
        meta.insert(
            "paths".into(),
            serde_json::to_string(p).expect("paths serialise"),
        );
    }
    let bytes =
        safetensors::tensor::serialize(tensors, Some(meta)).map_err(|e| file_err(path, e))?;
    curio_core::write_atomic(path, &bytes).map_err(|e| file_err(path, e))
}

fn read_safetensors(path: &Path, bytes: &[u8]) -> Result<Arrays, FeatureError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| {
        file_err(
            path,
            format!("neither a .npz archive nor a readable safetensors file ({e})"),
        )
    })?;
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| file_err(path, e))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let tensor = |name: &str| {
        st.tensor(name).map_err(|_| {
            file_err(
                path,
                format!("no tensor `{name}` (it has: {})", names(st.names())),
            )
        })
    };
    let f = tensor("features")?;
    let shape = f.shape().to_vec();
    let [rows, dim] = shape[..] else {
        return Err(file_err(
            path,
            format!("`features` has shape {shape:?}; expected (N, dim)"),
        ));
    };
    let features = match f.dtype() {
        Dtype::F32 => f
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        Dtype::F64 => f
            .data()
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect(),
        d => {
            return Err(file_err(
                path,
                format!("`features` is {d:?}; expected float32"),
            ))
        }
    };
    let features = Array2::from_shape_vec((rows, dim), features).map_err(|e| file_err(path, e))?;
    let ints = |name: &str| -> Result<Vec<i64>, FeatureError> {
        let t = tensor(name)?;
        if t.shape().len() != 1 {
            return Err(file_err(
                path,
                format!("`{name}` has shape {:?}; expected (N,)", t.shape()),
            ));
        }
        let d = t.data();
        Ok(match t.dtype() {
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::U32 => d
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::I16 => d
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::U16 => d
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::I8 => d.iter().map(|&b| b as i8 as i64).collect(),
            Dtype::U8 => d.iter().map(|&b| b as i64).collect(),
            other => {
                return Err(file_err(
                    path,
                    format!("`{name}` is {other:?}; expected integers"),
                ))
            }
        })
    };
    let strings = |key: &str| -> Result<Option<Vec<String>>, FeatureError> {
        meta.get(key)
            .map(|s| {
                serde_json::from_str(s).map_err(|e| {
                    file_err(
                        path,
                        format!("metadata `{key}` is not a JSON list of strings ({e})"),
                    )
                })
            })
            .transpose()
    };
    Ok(Arrays {
        features,
        labels: ints("labels")?,
        instance: ints("instance")?,
        classes: strings("classes")?.ok_or_else(|| {
            file_err(
                path,
                "no metadata entry `classes` (a JSON list of the class names)",
            )
        })?,
        paths: strings("paths")?,
    })
}

fn names<S: AsRef<str>>(it: impl IntoIterator<Item = S>) -> String {
    let mut v: Vec<String> = it.into_iter().map(|s| s.as_ref().to_string()).collect();
    v.sort_unstable();
    v.join(", ")
}

/// One array of an `.npz` archive, read whole.
enum Npy {
    Float(Vec<f32>, Vec<u64>),
    Int(Vec<i64>, Vec<u64>),
    Text(Vec<String>, Vec<u64>),
}

fn read_npz(path: &Path, bytes: &[u8]) -> Result<Arrays, FeatureError> {
    use npyz::{DType, TypeChar};
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| file_err(path, format!("not a readable .npz archive ({e})")))?;
    let present: Vec<String> = zip
        .file_names()
        .filter_map(|f| npyz::npz::array_name_from_file_name(f).map(str::to_string))
        .collect();
    let mut array = |name: &str, required: bool| -> Result<Option<Npy>, FeatureError> {
        let entry = npyz::npz::file_name_from_array_name(name);
        let mut file = match zip.by_name(&entry) {
            Ok(f) => f,
            Err(_) if !required => return Ok(None),
            Err(_) => {
                return Err(file_err(
                    path,
                    format!("no array `{name}` (it has: {})", names(&present)),
                ))
            }
        };
        let mut buf = Vec::new();
        file.read_to_end(&mut buf).map_err(|e| file_err(path, e))?;
        let npy = npyz::NpyFile::new(&buf[..])
            .map_err(|e| file_err(path, format!("array `{name}`: {e}")))?;
        let shape = npy.shape().to_vec();
        let err = |e: std::io::Error| file_err(path, format!("array `{name}`: {e}"));
        let DType::Plain(ts) = npy.dtype() else {
            return Err(file_err(
                path,
                format!("array `{name}` is a structured array"),
            ));
        };
        let (c, size) = (ts.type_char(), ts.size_field());
        Ok(Some(match (c, size) {
            (TypeChar::Float, 4) => Npy::Float(npy.into_vec::<f32>().map_err(err)?, shape),
            (TypeChar::Float, 8) => Npy::Float(
                npy.into_vec::<f64>()
                    .map_err(err)?
                    .into_iter()
                    .map(|v| v as f32)
                    .collect(),
                shape,
            ),
            (TypeChar::Int, 8) => Npy::Int(npy.into_vec::<i64>().map_err(err)?, shape),
            (TypeChar::Int, 4) => Npy::Int(widen(npy.into_vec::<i32>().map_err(err)?), shape),
            (TypeChar::Int, 2) => Npy::Int(widen(npy.into_vec::<i16>().map_err(err)?), shape),
            (TypeChar::Int, 1) => Npy::Int(widen(npy.into_vec::<i8>().map_err(err)?), shape),
            (TypeChar::Uint, 4) => Npy::Int(widen(npy.into_vec::<u32>().map_err(err)?), shape),
            (TypeChar::Uint, 2) => Npy::Int(widen(npy.into_vec::<u16>().map_err(err)?), shape),
            (TypeChar::Uint, 1) => Npy::Int(widen(npy.into_vec::<u8>().map_err(err)?), shape),
            (TypeChar::UnicodeStr | TypeChar::ByteStr, _) => {
                Npy::Text(npy.into_vec::<String>().map_err(err)?, shape)
            }
            _ => {
                return Err(file_err(
                    path,
                    format!(
                        "array `{name}` has dtype {}, which Curio does not read here",
                        ts
                    ),
                ))
            }
        }))
    };
    let features = match array("features", true)? {
        Some(Npy::Float(v, s)) if s.len() == 2 => {
            Array2::from_shape_vec((s[0] as usize, s[1] as usize), v)
                .map_err(|e| file_err(path, e))?
        }
        Some(Npy::Float(_, s)) => {
            return Err(file_err(
                path,
                format!("`features` has shape {s:?}; expected (N, dim)"),
            ))
        }
        _ => return Err(file_err(path, "`features` is not a float array")),
    };
    let mut ints = |name: &str| match array(name, true)? {
        Some(Npy::Int(v, s)) if s.len() == 1 => Ok(v),
        Some(Npy::Int(_, s)) => Err(file_err(
            path,
            format!("`{name}` has shape {s:?}; expected (N,)"),
        )),
        _ => Err(file_err(path, format!("`{name}` is not an integer array"))),
    };
    let labels = ints("labels")?;
    let instance = ints("instance")?;
    let mut texts = |name: &str, required: bool| match array(name, required)? {
        None => Ok(None),
        Some(Npy::Text(v, s)) if s.len() == 1 => Ok(Some(v)),
        Some(_) => Err(file_err(
            path,
            format!("`{name}` is not a 1-d array of strings"),
        )),
    };
    let classes = texts("classes", true)?.unwrap_or_default();
    let paths = texts("paths", false)?;
    Ok(Arrays {
        features,
        labels,
        instance,
        classes,
        paths,
    })
}

fn widen<T: Into<i64>>(v: Vec<T>) -> Vec<i64> {
    v.into_iter().map(Into::into).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arrays() -> Arrays {
        // Two classes, three instances (ids 7, 3, 9) and two test rows.
        Arrays {
            features: Array2::from_shape_fn((7, 4), |(r, c)| (r * 4 + c) as f32 * 0.5),
            labels: vec![0, 0, 1, 1, 0, 1, 0],
            instance: vec![7, 7, 3, 3, 9, -1, -1],
            classes: vec!["cup".into(), "pear".into()],
            paths: None,
        }
    }

    #[test]
    fn a_written_file_reads_back_as_the_same_features() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mine.safetensors");
        write(&arrays(), &path).unwrap();
        let f = read(&path).unwrap();
        assert_eq!(f.features, arrays().features);
        assert_eq!(f.labels, vec![0, 0, 1, 1, 0, 1, 0]);
        // Instances numbered in the order of their ids: 3 -> 0, 7 -> 1, 9 -> 2.
        assert_eq!(f.instance, vec![1, 1, 0, 0, 2, -1, -1]);
        assert_eq!(f.meta.instances, ["instance 3", "instance 7", "instance 9"]);
        assert_eq!(f.meta.backbone, PRECOMPUTED);
        assert_eq!(f.meta.sources[5], format!("{}#5", path.display()));
        // The same numbers from the arrays directly: the same file, the same digest.
        let direct = from_arrays(arrays(), &path).unwrap();
        assert_eq!(direct, f);
        let mut other = arrays();
        other.features[[0, 0]] += 1.0;
        assert_ne!(
            from_arrays(other, &path).unwrap().meta.inputs_sha256,
            f.meta.inputs_sha256
        );
        // Relative image paths are the file's folder's.
        let mut with_paths = arrays();
        with_paths.paths = Some((0..7).map(|r| format!("img/{r}.png")).collect());
        write(&with_paths, &path).unwrap();
        let f = read(&path).unwrap();
        assert_eq!(
            f.meta.sources[2],
            dir.path().join("img/2.png").display().to_string()
        );
    }

    #[test]
    fn arrays_that_disagree_are_refused_naming_the_file_and_the_array() {
        let path = Path::new("/data/feats.npz");
        type Mutation = Box<dyn Fn(&mut Arrays)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (
                Box::new(|a| a.labels.pop().map(drop).unwrap()),
                "`labels` has 6 entries",
            ),
            (Box::new(|a| a.instance.push(1)), "`instance` has 8 entries"),
            (
                Box::new(|a| a.labels[3] = 2),
                "label 2 (row 3) has no class name",
            ),
            (
                Box::new(|a| a.labels[3] = -1),
                "label -1 (row 3) has no class name",
            ),
            (
                Box::new(|a| a.classes[1] = "cup".into()),
                "lists \"cup\" twice",
            ),
            (Box::new(|a| a.instance[0] = -2), "instance -2 (row 0)"),
            (
                Box::new(|a| a.labels[1] = 1),
                "instance 7 has rows of two classes",
            ),
            (
                Box::new(|a| a.features[[2, 1]] = f32::NAN),
                "row 2 of `features` is not finite",
            ),
            (
                Box::new(|a| a.instance[5..].copy_from_slice(&[3, 9])),
                "no test row",
            ),
            (
                Box::new(|a| a.paths = Some(vec!["x.png".into()])),
                "`paths` has 1 entries",
            ),
        ];
        for (mutate, expected) in cases {
            let mut a = arrays();
            mutate(&mut a);
            let e = from_arrays(a, path).unwrap_err().to_string();
            assert!(
                e.contains("/data/feats.npz") && e.contains(expected),
                "{expected}: {e}"
            );
        }
    }
}
