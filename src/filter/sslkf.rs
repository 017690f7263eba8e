//! TODO(issue 2).
use super::{AxisConfig, AxisEstimate, BatchEstimator, spec::SslkfParams};
use crate::design::DesignError;

/// TODO.
#[derive(Debug)]
pub struct SslkfBank;

impl SslkfBank {
    /// TODO.
    pub fn from_params(
        _p: &SslkfParams,
        _axis: &AxisConfig,
        _axes: usize,
    ) -> Result<Self, DesignError> {
        todo!()
    }
}

impl BatchEstimator for SslkfBank {
    fn axes(&self) -> usize {
        todo!()
    }
    fn reset_axis(&mut self, _axis: usize, _count: i32) {
        todo!()
    }
    fn step(&mut self, _counts: &[i32], _expected_accel: &[f32], _periods: u32) {
        todo!()
    }
    fn write(&self, _out: &mut [AxisEstimate]) {
        todo!()
    }
}
