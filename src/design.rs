//! Gain design. TODO(issue 2): pole placement, Riccati, fixed-point scaling.

/// Why a design was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DesignError {
    /// Placeholder.
    Todo,
}

impl core::fmt::Display for DesignError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{self:?}")
    }
}

impl std::error::Error for DesignError {}
