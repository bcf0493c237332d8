//! The parameters of the built-in query kinds that the registry reads itself.

use curio_core::{Checked, QueryStrategy};
use serde::Deserialize;

use crate::{role, Component, Registry, RegistryError};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SoftmaxParams {
    #[serde(default = "lowest")]
    pub(crate) pick: String,
}

fn lowest() -> String {
    "lowest".into()
}

impl Checked for SoftmaxParams {
    type Output = curio_query::Uncertainty;
    fn check(&self) -> Result<Self::Output, curio_core::ParamError> {
        use curio_query::UncertaintyKind::*;
        match self.pick.as_str() {
            "lowest" => Ok(curio_query::Uncertainty::new(LeastConfident)),
            "highest" => Ok(curio_query::Uncertainty::new(MostConfident)),
            other => Err(curio_core::ParamError::new(
                "softmax",
                "pick",
                other,
                "\"lowest\" (least confident) or \"highest\"",
            )),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct NoParams {}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct OracleNovelParams {}

/// `oracle-gate`'s own field, beside `inner` and `rank`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct OracleGateParams {
    /// With `rank`: take whichever of `rank`'s and `inner`'s picks is new.
    #[serde(default)]
    pub(crate) switch: bool,
}

impl Checked for OracleNovelParams {
    type Output = curio_query::OracleGate;
    fn check(&self) -> Result<Self::Output, curio_core::ParamError> {
        Ok(curio_query::OracleGate::novel())
    }
}

/// `inner`, `rank` and the rest of a gated composite's section.
pub(crate) type GatedParts = (
    Box<dyn QueryStrategy>,
    Option<Box<dyn QueryStrategy>>,
    Component,
);

/// The label-free strategies a gated composite (`hybrid`, `oracle-gate`) shows the candidates
/// to without their labels: `inner` (margin when absent) and the optional `rank`, and the
/// section less both. A strategy that reads labels (a diagnostic) is refused there, since it
/// would fail at its first question.
pub(crate) fn gated_parts(
    section: &Component,
    reg: &Registry,
) -> Result<GatedParts, RegistryError> {
    let (inner, rest) = reg.inner_query(section, "inner", "margin")?;
    let (rank, rest) = reg.optional_inner_query(&rest, "rank")?;
    for (key, q) in std::iter::once(("inner", &inner)).chain(rank.iter().map(|r| ("rank", r))) {
        if q.reads_labels() {
            return Err(RegistryError::Params {
                role: role::QUERY,
                kind: section.kind.clone(),
                message: format!(
                    "{key}: `{}` reads the candidates' true labels, and `{}` shows its {key} none; use a label-free strategy",
                    q.name(),
                    section.kind
                ),
            });
        }
    }
    Ok((inner, rank, rest))
}
