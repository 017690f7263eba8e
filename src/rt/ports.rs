//! The server's iceoryx2 side: the port set of an instance ([`ServerPorts`])
//! and the estimate publisher ([`EstimateSender`]). The server and the
//! bench's floor forwarder both use these, so the floor differs from the
//! server only in "no filter".
//!
//! iceoryx2 0.10 allocates a little on some port operations (a loan, a
//! connection change, a WaitSet wake-up); every such call is wrapped in
//! [`alloc::foreign`], so that `rt_allocations` counts only this crate's own.

use crate::clock;
use crate::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, EstimateHeader, SampleHeader, frame_flags,
};
use crate::ipc::error::{ClientError, iceoryx};
use crate::ipc::qos;
use crate::ipc::services::ServiceNames;
use crate::rt::alloc;
use crate::rt::wait::WaitStrategy;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetGuard;
use std::time::Duration;

type Ipc = ipc::Service;

/// A received sample frame (header + `[AxisSample]`), still in shared memory.
pub type SampleFrame = iceoryx2::sample::Sample<Ipc, [AxisSample], SampleHeader>;

type EstimateLoan = iceoryx2::sample_mut_uninit::SampleMutUninit<
    Ipc,
    [core::mem::MaybeUninit<AxisEstimate>],
    EstimateHeader,
>;

/// Every port the loop needs, created before the first frame: the samples
/// subscriber and its `samples-ready` listener (in a WaitSet for `event` and `hybrid`),
/// the estimates publisher and its `estimates-ready` notifier.
#[derive(Debug)]
pub struct ServerPorts {
    names: ServiceNames,
    samples: qos::SamplesSubscriber,
    samples_ready: Listener<Ipc>,
    estimates: qos::EstimatesPublisher,
    estimates_ready: Notifier<Ipc>,
    waitset: WaitSet<Ipc>,
    /// The `samples` service itself: its dynamic config lists the live publishers.
    samples_service: qos::SamplesService,
    // Dropped last: the ports above belong to it.
    _node: Node<Ipc>,
}

impl ServerPorts {
    /// Open (or create) the instance's services with the contract QoS and
    /// create the ports; `role` names the node (`encoder-estimator-<role>`),
    /// `axes` sizes the estimate slices.
    pub fn open(names: &ServiceNames, role: &str, axes: usize) -> Result<Self, ClientError> {
        let node = qos::create_server_node(role)?;
        let samples_svc = qos::samples_service(&node, names)?;
        let estimates_svc = qos::estimates_service(&node, names)?;
        let samples_ready_svc = qos::samples_ready_service(&node, names)?;
        let estimates_ready_svc = qos::estimates_ready_service(&node, names)?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| iceoryx("create WaitSet", &names.samples_ready, e))?;
        Ok(Self {
            names: names.clone(),
            samples: qos::samples_subscriber(&samples_svc)?,
            samples_ready: qos::listener(&samples_ready_svc)?,
            estimates: qos::estimates_publisher(&estimates_svc, axes)?,
            estimates_ready: qos::notifier(&estimates_ready_svc)?,
            waitset,
            samples_service: samples_svc,
            _node: node,
        })
    }

    /// For `event` and `hybrid` (which blocks while no source sends): attach
    /// `samples-ready` to the WaitSet (keep the guard for the run). `spin`
    /// never blocks in iceoryx2: `None`.
    pub fn attach(
        &self,
        wait: WaitStrategy,
    ) -> Result<Option<WaitSetGuard<'_, '_, Ipc>>, ClientError> {
        if wait == WaitStrategy::Spin {
            return Ok(None);
        }
        self.waitset
            .attach_notification(&self.samples_ready)
            .map(Some)
            .map_err(|e| iceoryx("attach to WaitSet", &self.names.samples_ready, e))
    }

    /// The oldest queued sample frame, if any.
    #[inline]
    pub fn take(&self) -> Option<SampleFrame> {
        // iceoryx2 allocates when publishers connect or leave: counted apart.
        alloc::foreign(|| self.samples.receive().ok().flatten())
    }

    /// Whether `publisher` still has a port on `samples`: a look at the
    /// service's dynamic config in shared memory (no system call). A publisher
    /// dropped (its process exited, cleanly or by SIGTERM/SIGINT) is gone at
    /// once; a SIGKILLed one stays listed until its dead node is cleaned up
    /// (`ipc::client::cleanup_dead_nodes`, or any process creating a node).
    /// iceoryx2 0.10 allocates the listing's snapshot: counted apart, and the
    /// server calls this at most once every few periods, never for a frame of
    /// the followed publisher.
    pub fn publisher_connected(&self, publisher: iceoryx2::identifiers::UniquePublisherId) -> bool {
        let mut found = false;
        alloc::foreign(|| {
            self.samples_service.dynamic_config().list_publishers(|p| {
                if p.publisher_id == publisher {
                    found = true;
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            });
        });
        found
    }

    /// Block on `samples-ready` for at most `timeout_ns` (`event`, and `hybrid`
    /// while no source sends), draining it.
    #[inline]
    pub fn block(&self, timeout_ns: u64) {
        // The WaitSet allocates a little per wake-up in iceoryx2 0.10: counted apart.
        let _ = alloc::foreign(|| {
            self.waitset.wait_and_process_once_with_timeout(
                |_| {
                    let _ = self.samples_ready.try_wait(|_| {});
                    CallbackProgression::Continue
                },
                Duration::from_nanos(timeout_ns),
            )
        });
    }
}

/// Why an estimate frame was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublishError {
    /// No sample could be loaned (every loan in use, or shared memory exhausted).
    Loan,
    /// iceoryx2 refused to send.
    Send,
}

impl core::fmt::Display for PublishError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Loan => "no estimate sample could be loaned",
            Self::Send => "iceoryx2 could not send the estimate sample",
        })
    }
}

impl std::error::Error for PublishError {}

/// Publishes estimate frames from a sample loaned ahead of time, so that the
/// loan (iceoryx2 0.10 allocates and takes its pool lock) is off the path
/// between receiving a frame and publishing its answer.
pub struct EstimateSender<'a> {
    ports: &'a ServerPorts,
    axes: usize,
    next: Option<EstimateLoan>,
    output_sequence: u64,
}

impl core::fmt::Debug for EstimateSender<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("EstimateSender")
            .field("axes", &self.axes)
            .field("loaned_ahead", &self.next.is_some())
            .field("output_sequence", &self.output_sequence)
            .finish()
    }
}

impl<'a> EstimateSender<'a> {
    /// A sender of `axes`-axis frames; loans the first sample now (faulting the
    /// publish path in before the first frame).
    pub fn new(ports: &'a ServerPorts, axes: usize) -> Self {
        let mut s = Self {
            ports,
            axes,
            next: None,
            output_sequence: 0,
        };
        s.loan_ahead();
        s
    }

    /// Loan the next sample now (between frames).
    #[inline]
    pub fn loan_ahead(&mut self) {
        if self.next.is_none() {
            self.next = alloc::foreign(|| self.ports.estimates.loan_slice_uninit(self.axes)).ok();
        }
    }

    /// Publish one estimate frame answering `input`: `fill` writes the
    /// estimates straight into the loaned shared memory (`axes` elements,
    /// zero-initialised), then the header is stamped — `LATE` added when
    /// publish − sample time exceeds `budget_ns` — and the frame is sent and
    /// notified. Returns the publish time.
    #[inline]
    pub fn publish(
        &mut self,
        input: &SampleHeader,
        receive_ns: u64,
        mut flags: u32,
        budget_ns: u64,
        fill: impl FnOnce(&mut [AxisEstimate]),
    ) -> Result<u64, PublishError> {
        let loan = match self.next.take() {
            Some(s) => s,
            None => alloc::foreign(|| self.ports.estimates.loan_slice_uninit(self.axes))
                .map_err(|_| PublishError::Loan)?,
        };
        let mut sample = loan.write_from_fn(|_| AxisEstimate::default());
        fill(sample.payload_mut());
        let publish_ns = clock::monotonic_ns();
        if publish_ns.saturating_sub(input.sample_time_ns) > budget_ns {
            flags |= frame_flags::LATE;
        }
        self.output_sequence += 1;
        *sample.user_header_mut() = EstimateHeader {
            sequence: input.sequence,
            sample_time_ns: input.sample_time_ns,
            receive_time_ns: receive_ns,
            publish_time_ns: publish_ns,
            output_sequence: self.output_sequence,
            compute_ns: (publish_ns - receive_ns).min(u64::from(u32::MAX)) as u32,
            flags,
            axis_count: self.axes as u32,
            abi_version: ABI_VERSION,
        };
        alloc::foreign(|| sample.send()).map_err(|_| PublishError::Send)?;
        let _ = alloc::foreign(|| self.ports.estimates_ready.notify());
        Ok(publish_ns)
    }
}
