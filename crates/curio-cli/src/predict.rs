//! `curio predict`: a saved learner state's guess for new images, with how novel each looks.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use curio_learner::Learner;
use curio_novelty::{Exclude, NoveltyModel, NoveltyParams, Reference};
use curio_registry::{Component, LearnerState, Registry};

use crate::session::{guess, Session};

/// One image's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// The image, as given.
    pub image: PathBuf,
    /// The most probable class, by name.
    pub class: String,
    /// Its probability.
    pub probability: f64,
    /// The Mahalanobis novelty of the image against the learner's clusters (`None` before the
    /// memory can be modelled: fewer than two clusters).
    pub novelty: Option<f64>,
    /// The share of the learner's own past instances (each scored with itself left out) that
    /// are less novel than this image: near 1, it looks unlike anything learned.
    pub novel_share: Option<f64>,
}

/// The backbone section a state's features came from: the config's, or the one the state
/// recorded (`extra.backbone`, written by `curio ask` and `curio label-studio`).
fn backbone_of(
    config: Option<&Path>,
    state: &LearnerState,
    state_path: &Path,
    cache: &Path,
) -> Result<Component> {
    let backbone = match config {
        Some(c) => curio_eval::EvalConfig::load(c)?.backbone,
        None => {
            let Some(b) = state.extra.get("backbone") else {
                bail!(
                    "{}: this state does not record its backbone (it was written before states did); give the config it was made with: --config",
                    state_path.display()
                );
            };
            serde_json::from_value(b.clone()).with_context(|| {
                format!(
                    "{}: extra.backbone is not a backbone section",
                    state_path.display()
                )
            })?
        }
    };
    Ok(curio_eval::config::backbone_section(&backbone, cache)?.0)
}

/// Predict every image with the state at `state_path`; every input is checked before the
/// backbone runs.
pub fn predict(
    cache: &Path,
    config: Option<&Path>,
    state_path: &Path,
    images: &[PathBuf],
    registry: &Registry,
) -> Result<Vec<Prediction>> {
    if !state_path.exists() {
        bail!("{}: no such state file", state_path.display());
    }
    let state = LearnerState::load(state_path)?;
    if state.class_names.is_empty() {
        bail!(
            "{}: nothing learned yet, so there is nothing to predict with",
            state_path.display()
        );
    }
    if let Some(missing) = images.iter().find(|p| !p.is_file()) {
        bail!("{}: no such image file", missing.display());
    }
    let section = backbone_of(config, &state, state_path, cache)?;
    let net = registry.backbone(&section)?;
    Session::check_extractor(
        &state,
        &format!("{} {}", net.name(), net.fingerprint()),
        state_path,
    )?;
    let learner: Learner = state.restore(registry, state_path)?;
    let decoded = images
        .iter()
        .map(|p| {
            image::open(p)
                .map(|i| i.to_rgb8())
                .with_context(|| format!("{}: cannot decode image", p.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let model = NoveltyModel::fit(learner.memory(), &NoveltyParams::default());
    let known = model
        .as_ref()
        .map(|m| m.references(Reference::Instances, usize::MAX).known)
        .unwrap_or_default();
    let mut out = Vec::with_capacity(images.len());
    for (paths, imgs) in images.chunks(32).zip(decoded.chunks(32)) {
        let x = net.extract(imgs)?;
        for (path, row) in paths.iter().zip(x.rows()) {
            let one = row.insert_axis(ndarray::Axis(0));
            let (class, probability) =
                guess(&learner, &state.class_names, one)?.context("nothing learned yet")?;
            let novelty = model.as_ref().and_then(|m| {
                let v: Vec<f64> = row.iter().map(|&f| f as f64).collect();
                m.score(&m.point(&v), Exclude::Nothing)
            });
            let novel_share = novelty
                .filter(|_| !known.is_empty())
                .map(|s| known.iter().filter(|&&k| k < s).count() as f64 / known.len() as f64);
            out.push(Prediction {
                image: path.clone(),
                class,
                probability,
                novelty,
                novel_share,
            });
        }
    }
    Ok(out)
}

/// The lines `curio predict` prints: one per image.
pub fn lines(predictions: &[Prediction]) -> String {
    predictions
        .iter()
        .map(|p| {
            let novelty = match (p.novelty, p.novel_share) {
                (Some(n), Some(s)) => format!(
                    "novelty {n:.2}, more novel than {:.0}% of the instances it learned",
                    100.0 * s
                ),
                (Some(n), None) => format!("novelty {n:.2}"),
                _ => "novelty unknown (too little learned)".into(),
            };
            format!(
                "{}: {} ({:.1}%), {novelty}\n",
                p.image.display(),
                p.class,
                100.0 * p.probability
            )
        })
        .collect()
}
