//! The one error type of the core crate.
//!
//! User input is validated at the boundary and reported with one of these variants; a
//! panic means a bug in this crate. The Python bindings map each variant to one exception
//! class (`InputError`, `FormatError`, `NumericalError`).

/// Everything the core library reports as a failure.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An array has the wrong length: `what` names it.
    #[error("{what}: expected {expected}, got {got}")]
    ShapeMismatch { what: &'static str, expected: usize, got: usize },
    /// An index (of a vertex, a control point, a frame) points outside its array.
    #[error("{what} index {index} is out of range (there are {len})")]
    IndexOutOfRange { what: &'static str, index: usize, len: usize },
    /// A coordinate or value is NaN or infinite.
    #[error("non-finite {what} at index {index}")]
    NonFinite { what: &'static str, index: usize },
    /// Input that is well formed but unusable, with the reason.
    #[error("{0}")]
    InvalidInput(String),
    /// A numerical step failed (a factorisation that is not positive definite, say).
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// A model file is corrupt, truncated, or of an unknown version.
    #[error("{0}")]
    Format(String),
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
