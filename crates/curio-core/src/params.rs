use crate::ParamError;

/// Hyperparameters that can be checked into a valid component (the linfa pattern: a plain,
/// deserialisable params struct, and `check()` that returns the component or names the bad field).
pub trait Checked {
    /// The checked component.
    type Output;
    /// Validate every field.
    fn check(&self) -> Result<Self::Output, ParamError>;
}

/// `value` must be finite.
pub fn check_finite(component: &str, field: &str, value: f64) -> Result<f64, ParamError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ParamError::new(component, field, value, "a finite number"))
    }
}

/// `value` must be finite and strictly positive.
pub fn check_positive(component: &str, field: &str, value: f64) -> Result<f64, ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(ParamError::new(
            component,
            field,
            value,
            "a finite number > 0",
        ))
    }
}

/// `value` must lie in `[lo, hi]`.
pub fn check_range(
    component: &str,
    field: &str,
    value: f64,
    lo: f64,
    hi: f64,
) -> Result<f64, ParamError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(value)
    } else {
        Err(ParamError::new(
            component,
            field,
            value,
            format!("a number in [{lo}, {hi}]"),
        ))
    }
}
