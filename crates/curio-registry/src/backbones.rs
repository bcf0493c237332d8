//! The backbone kinds: the built-in networks, `onnx`, and `concat` (extractors side by side).

use curio_core::FeatureExtractor;
use serde::{Deserialize, Serialize};

use crate::component::deserialize_params;
use crate::{parse_params, role, Component, Registry, RegistryError};

/// Parameters of the built-in backbones (`kind` = `efficientnet-lite0`, `mobilenet-v2`, `resnet18`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackboneParams {
    /// Square input side fed to the network.
    pub input_size: usize,
    /// Resize the shorter side to this, then centre-crop `input_size` (the authors' 256/224).
    pub resize_shorter: Option<usize>,
    /// A weight file (safetensors or zip `.pth`); required for resnet18, fetched otherwise.
    pub weights: Option<std::path::PathBuf>,
    /// Where fetched weights are cached (default: `curio_weights::cache_dir`).
    pub cache_dir: Option<std::path::PathBuf>,
}

impl Default for BackboneParams {
    fn default() -> Self {
        Self {
            input_size: 128,
            resize_shorter: None,
            weights: None,
            cache_dir: None,
        }
    }
}

/// A built-in network's parameters, checked (no weights are read): an error names the field.
pub(crate) fn network_params(
    c: &Component,
) -> Result<(curio_backbone::BackboneKind, BackboneParams), RegistryError> {
    let role = role::BACKBONE;
    let p: BackboneParams = deserialize_params(role, c)?;
    if p.input_size < 32 {
        return Err(curio_core::ParamError::new(
            &c.kind,
            "input_size",
            p.input_size,
            "an integer >= 32",
        )
        .into());
    }
    if let Some(r) = p.resize_shorter {
        if r < p.input_size {
            return Err(curio_core::ParamError::new(
                &c.kind,
                "resize_shorter",
                r,
                format!(
                    "an integer >= input_size ({}): the centre crop must fit inside the resized image",
                    p.input_size
                ),
            )
            .into());
        }
    }
    let kind = curio_backbone::BackboneKind::parse(&c.kind).map_err(|e| RegistryError::Build {
        role,
        kind: c.kind.clone(),
        message: e.to_string(),
    })?;
    Ok((kind, p))
}

pub(crate) fn build_backbone(c: &Component) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let fail = |m: String| RegistryError::Build {
        role: role::BACKBONE,
        kind: c.kind.clone(),
        message: m,
    };
    let (kind, p) = network_params(c)?;
    let weights = match p.weights {
        Some(w) => w,
        None => {
            let cache = curio_weights::cache_dir(p.cache_dir.as_deref());
            curio_weights::fetch(kind.name(), &cache, &Default::default())
                .map_err(|e| fail(e.to_string()))?
        }
    };
    let net = curio_backbone::Backbone::load(
        kind,
        &weights,
        kind.preprocessing(p.input_size, p.resize_shorter),
    )
    .map_err(|e| fail(e.to_string()))?;
    Ok(Box::new(net))
}

/// `kind = "onnx"`: any ONNX image model, checked against its parameters when built.
pub(crate) fn build_onnx(c: &Component) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let mut c = c.clone();
    // Every backbone section is given the weight cache; a local model file needs none.
    c.params.remove("cache_dir");
    let p = parse_params::<curio_onnx::OnnxParams>(role::BACKBONE, &c)?;
    let net = curio_onnx::OnnxBackbone::load(&p).map_err(|e| RegistryError::Build {
        role: role::BACKBONE,
        kind: c.kind.clone(),
        message: e.to_string(),
    })?;
    Ok(Box::new(net))
}

/// The backbone kind whose rows are other backbones' rows side by side.
pub const CONCAT: &str = "concat";
/// The backbone kind of features made elsewhere, read from a file rather than extracted.
pub const PRECOMPUTED: &str = "precomputed";

/// `kind = "concat", parts = [{ kind = ..., unit = true, ... }, ...]`: every part built through
/// the registry (with the section's `cache_dir`), `unit` taken out of each.
pub(crate) fn build_concat(
    c: &Component,
    reg: &Registry,
) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let fail = |m: String| RegistryError::Params {
        role: role::BACKBONE,
        kind: CONCAT.into(),
        message: m,
    };
    let mut rest = c.params.clone();
    let cache = rest.remove("cache_dir");
    let parts = match rest.remove("parts") {
        Some(toml::Value::Array(a)) if !a.is_empty() => a,
        Some(toml::Value::Array(_)) => {
            return Err(fail(
                "parts: the list is empty; give at least one backbone".into(),
            ))
        }
        Some(other) => {
            return Err(fail(format!(
                "parts: expected a list of backbone tables, found {other}"
            )))
        }
        None => {
            return Err(fail(
                "missing field `parts` (a list of backbone tables)".into(),
            ))
        }
    };
    if let Some(k) = rest.keys().next() {
        return Err(fail(format!("unknown field `{k}`, expected `parts`")));
    }
    let mut built = Vec::with_capacity(parts.len());
    for (i, part) in parts.into_iter().enumerate() {
        let at = |m: String| fail(format!("parts[{i}]: {m}"));
        let toml::Value::Table(mut t) = part else {
            return Err(at(
                "expected a table such as { kind = \"mobilenet-v2\" }".into()
            ));
        };
        let unit = match t.remove("unit") {
            None => false,
            Some(toml::Value::Boolean(b)) => b,
            Some(other) => return Err(at(format!("unit: expected true or false, found {other}"))),
        };
        let kind = match t.remove("kind") {
            Some(toml::Value::String(k)) => k,
            _ => return Err(at("missing `kind` (a backbone kind)".into())),
        };
        if kind == PRECOMPUTED {
            return Err(at(
                "precomputed features cannot be a part: they are not extracted from images".into(),
            ));
        }
        if let Some(cache) = &cache {
            t.entry("cache_dir").or_insert_with(|| cache.clone());
        }
        let section = Component { kind, params: t };
        let extractor = reg.backbone(&section).map_err(|e| at(e.to_string()))?;
        built.push(curio_core::Part { extractor, unit });
    }
    Ok(Box::new(
        curio_core::Concat::new(built).map_err(|e| fail(e.to_string()))?,
    ))
}
