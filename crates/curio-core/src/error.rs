use thiserror::Error;

/// An invalid hyperparameter: names the component, the field and the rejected value.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{component}: invalid value `{value}` for field `{field}`: expected {expected}")]
pub struct ParamError {
    /// The component whose parameters were checked, e.g. `agg-var`.
    pub component: String,
    /// The field that failed.
    pub field: String,
    /// The rejected value, as written.
    pub value: String,
    /// What would have been accepted.
    pub expected: String,
}

impl ParamError {
    /// A new error for `component.field = value`.
    pub fn new(
        component: impl Into<String>,
        field: impl Into<String>,
        value: impl ToString,
        expected: impl Into<String>,
    ) -> Self {
        Self {
            component: component.into(),
            field: field.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Everything that can go wrong inside the learning components.
#[derive(Debug, Error)]
pub enum CurioError {
    /// A hyperparameter was out of range.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// Feature vectors of the wrong width.
    #[error("feature dimension mismatch: expected {expected}, got {got}")]
    Dimension {
        /// The width the component was built for.
        expected: usize,
        /// The width it was given.
        got: usize,
    },
    /// A method was called with no data where some is required.
    #[error("empty input: {0}")]
    Empty(String),
    /// A component does not support the requested operation.
    #[error("{component} does not support {operation}")]
    Unsupported {
        /// The component.
        component: String,
        /// What it was asked to do.
        operation: String,
    },
    /// An error from candle (tensor maths).
    #[error("tensor error: {0}")]
    Tensor(String),
    /// An error from a clustering backend.
    #[error("clustering failed: {0}")]
    Clustering(String),
    /// A saved state that cannot be restored.
    #[error("invalid state: {0}")]
    State(String),
    /// A query strategy's choice that is not one: positions out of range, repeated, or not as
    /// many as asked for, or scores not one per candidate.
    #[error("query strategy `{strategy}` chose badly: {message}")]
    Selection {
        /// The strategy's name.
        strategy: String,
        /// What is wrong with its choice.
        message: String,
    },
    /// Anything else a backbone or data source reports.
    #[error("{0}")]
    Other(String),
}

/// Result with [`CurioError`].
pub type Result<T, E = CurioError> = std::result::Result<T, E>;
