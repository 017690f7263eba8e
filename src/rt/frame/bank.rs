//! The filter banks of a [`FrameProcessor`]: which axes each serves, slot
//! by slot, and a prepared [`Retune`] that swaps one in between frames.

use crate::filter::{AxisConfig, BatchEstimator, FilterSpec, SpecError};
use crate::ipc::abi::AxisEstimate;
#[cfg(doc)]
use crate::rt::frame::FrameProcessor;

#[derive(Debug)]
pub(super) struct Bank {
    pub(super) filter: Box<dyn BatchEstimator>,
    /// Which axes the bank's slots are.
    pub(super) axes: BankAxes,
    /// Gather/scatter buffers (slot order; used for `BankAxes::List`), one
    /// per slot, so that a bank can become a list without allocating.
    pub(super) counts: Vec<i32>,
    pub(super) accel: Vec<f32>,
    pub(super) edge_age: Vec<u32>,
    pub(super) out: Vec<AxisEstimate>,
    /// Room for the slot list when a range loses an axis to a retune.
    pub(super) spare: Vec<usize>,
}

/// `FrameProcessor::owner` of an axis no bank serves.
pub(super) const NO_BANK: (usize, usize) = (usize::MAX, usize::MAX);

/// Set in a slot of a `BankAxes::List` whose axis moved to another bank:
/// still stepped (with its last count), never written. The axis stays in the
/// other bits, so a list stays sorted by `axis & !RETIRED` (`Bank::retire`
/// merges it with the moved axes), and an index with this bit is out of range
/// of any frame.
pub(super) const RETIRED: usize = 1 << (usize::BITS - 1);

impl Bank {
    pub(super) fn new(filter: Box<dyn BatchEstimator>, list: Vec<usize>) -> Self {
        let n = list.len();
        Self {
            filter,
            axes: BankAxes::from_list(list),
            counts: vec![0; n],
            accel: vec![0.0; n],
            edge_age: vec![u32::MAX; n],
            out: vec![AxisEstimate::default(); n],
            spare: Vec::with_capacity(n),
        }
    }

    /// Stop serving the axes in `moved` (ascending, each once): they have a
    /// new bank. No allocation (a range becomes a list in `spare`).
    pub(super) fn retire(&mut self, moved: &[usize]) {
        if let BankAxes::Range(s, e) = self.axes {
            // How many of `moved` are in s..e.
            let within = moved.partition_point(|&a| a < e) - moved.partition_point(|&a| a < s);
            if within == 0 {
                return;
            }
            let mut list = core::mem::take(&mut self.spare);
            list.clear();
            // Every axis moved: the empty list, a bank that serves none. (A
            // range has its filter's slot count: the buffers are that long.)
            if within < e - s {
                list.extend(s..e);
            }
            self.axes = BankAxes::List(list);
        }
        // Both ascending (the list less its RETIRED slots): one merge pass.
        if let BankAxes::List(l) = &mut self.axes {
            let mut moved = moved.iter().peekable();
            for a in l.iter_mut().filter(|a| **a & RETIRED == 0) {
                while moved.next_if(|&&m| m < *a).is_some() {}
                if moved.peek() == Some(&&*a) {
                    *a |= RETIRED;
                }
            }
        }
    }

    /// Serves no axis any more.
    pub(super) fn is_empty(&self) -> bool {
        matches!(&self.axes, BankAxes::List(l) if l.iter().all(|&a| a & RETIRED != 0))
    }
}

/// The axes of a bank, slot by slot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum BankAxes {
    /// Axes `start..end`, in order (the usual case: no gather or scatter).
    Range(usize, usize),
    /// Any other set ([`RETIRED`]: a slot no axis uses any more).
    List(Vec<usize>),
}

impl BankAxes {
    fn from_list(axes: Vec<usize>) -> Self {
        let contiguous = axes.windows(2).all(|w| w[1] == w[0] + 1);
        match (axes.first(), axes.last()) {
            (Some(&a), Some(&b)) if contiguous => Self::Range(a, b + 1),
            _ => Self::List(axes),
        }
    }
}

/// A filter change prepared off the real-time path by [`Retune::new`] (which
/// designs and allocates), applied between frames by
/// [`FrameProcessor::apply_retune`] (which neither allocates nor frees: what
/// it replaces goes back inside the `Retune`, to be dropped by its sender).
#[derive(Debug)]
pub struct Retune {
    /// The axes the new bank serves, in slot order.
    pub(super) axes: Vec<usize>,
    /// The new bank (taken by `apply_retune`).
    pub(super) bank: Option<Bank>,
    /// What `apply_retune` removed.
    pub(super) replaced: Vec<Bank>,
}

impl Retune {
    /// Prepare `axes` (wire indices of a server with `total` axes, in any
    /// order; taken sorted, each once) to run `spec` on `axis`. Designs the
    /// filter; the error is the design's. An axis ≥ `total` makes
    /// [`FrameProcessor::apply_retune`] refuse the change.
    pub fn new(
        mut axes: Vec<usize>,
        total: usize,
        spec: &FilterSpec,
        axis: &AxisConfig,
    ) -> Result<Self, SpecError> {
        axes.sort_unstable();
        axes.dedup();
        let filter = spec.build(axis, axes.len())?;
        Ok(Self {
            bank: Some(Bank::new(filter, axes.clone())),
            axes,
            // Every bank a processor can hold (see `FrameProcessor::new`).
            replaced: Vec::with_capacity(2 * total + 1),
        })
    }

    /// The axes this change concerns.
    pub fn axes(&self) -> &[usize] {
        &self.axes
    }

    /// Whether [`FrameProcessor::apply_retune`] took the new bank.
    pub fn applied(&self) -> bool {
        self.bank.is_none()
    }
}
