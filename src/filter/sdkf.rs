//! TODO(issue 2).
use super::{AxisConfig, AxisEstimate, BatchEstimator, spec::SdkfParams};

/// TODO.
#[derive(Debug)]
pub struct SdkfBank;

impl SdkfBank {
    /// TODO.
    pub fn new(_p: &SdkfParams, _axis: &AxisConfig, _axes: usize) -> Self {
        todo!()
    }
}

impl BatchEstimator for SdkfBank {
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
