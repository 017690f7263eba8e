//! TODO(issue 2).
use super::{AxisConfig, AxisEstimate, BatchEstimator};

/// TODO.
#[derive(Debug)]
pub struct MMethodBank;
/// TODO.
#[derive(Debug)]
pub struct IirBank;
/// TODO.
#[derive(Debug)]
pub struct PllBank;

impl MMethodBank {
    /// TODO.
    pub fn new(_axis: &AxisConfig, _axes: usize) -> Self {
        todo!()
    }
}
impl IirBank {
    /// TODO.
    pub fn new(_tau: f64, _axis: &AxisConfig, _axes: usize) -> Self {
        todo!()
    }
}
impl PllBank {
    /// TODO.
    pub fn new(_bw: f64, _axis: &AxisConfig, _axes: usize) -> Self {
        todo!()
    }
}
macro_rules! todo_impl {
    ($t:ty) => {
        impl BatchEstimator for $t {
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
    };
}
todo_impl!(MMethodBank);
todo_impl!(IirBank);
todo_impl!(PllBank);
