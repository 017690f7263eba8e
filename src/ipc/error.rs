//! Errors of the IPC layer: [`ClientError`], and how iceoryx2's open, create
//! and port failures map to it. Used by [`qos`](super::qos) and
//! [`client`](super::client); imports neither.

use core::fmt;

use iceoryx2::prelude::{LogLevel, set_log_level_from_env_or};
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};

use super::services::InstanceNameError;

/// Why a client call failed. Every message says what to do about it.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum ClientError {
    /// The instance name is not a valid service-name component.
    InvalidInstance(InstanceNameError),
    /// No server published on the instance within the time asked for
    /// ([`EstimateStream::wait_for_server`](super::client::EstimateStream::wait_for_server)).
    ServerNotRunning {
        /// The instance that was waited for.
        instance: String,
    },
    /// A frame carried another [`ABI_VERSION`](super::abi::ABI_VERSION) than this client's.
    AbiVersionMismatch {
        /// Service the frame came from.
        service: String,
        /// Version in the frame.
        server: u32,
        /// This client's [`ABI_VERSION`](super::abi::ABI_VERSION).
        client: u32,
    },
    /// The server publishes a different number of axes than this client expects
    /// ([`EstimateStream::expect_axes`](super::client::EstimateStream::expect_axes)).
    AxisCountMismatch {
        /// Axes in the server's frame.
        server: usize,
        /// Axes this client expects.
        client: usize,
    },
    /// [`SampleSource::publish_slice`](super::client::SampleSource::publish_slice) got a slice of another length than the source's axes.
    WrongSliceLength {
        /// Axes the source was created with.
        expected: usize,
        /// Length of the slice given.
        actual: usize,
    },
    /// A received frame is inconsistent (its header claims more axes than its slice holds).
    MalformedFrame {
        /// Service the frame came from.
        service: String,
        /// What is wrong.
        detail: String,
    },
    /// The service exists with another payload or header layout (type name, size,
    /// alignment): another process created it from an older or foreign ABI.
    IncompatibleTypes {
        /// The service name.
        service: String,
    },
    /// The service exists with smaller limits or another overflow behaviour than
    /// the contract of [`qos`](super::qos) (another process created it with other QoS).
    IncompatibleQos {
        /// The service name.
        service: String,
        /// iceoryx2's reason.
        detail: String,
    },
    /// The service belongs to another user (iceoryx2 services are owner-only).
    PermissionDenied {
        /// The service name.
        service: String,
    },
    /// A wait was interrupted by a signal (SIGINT, SIGTERM).
    Interrupted,
    /// Any other iceoryx2 failure.
    Iceoryx {
        /// What was attempted.
        operation: &'static str,
        /// The service (or node) concerned.
        service: String,
        /// iceoryx2's error, its own value ([`IceoryxError::get`] to downcast it).
        error: IceoryxError,
    },
}

/// An iceoryx2 error kept as its own value (iceoryx2 0.10's are `Copy`
/// enums, one type per operation), so that a caller can downcast it to the
/// kind rather than parse text. Compared by type and variant (their `Debug`).
#[derive(Clone)]
pub struct IceoryxError(std::sync::Arc<dyn std::error::Error + Send + Sync>);

impl IceoryxError {
    /// Wraps one of iceoryx2's errors.
    pub fn new(e: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self(std::sync::Arc::new(e))
    }

    /// The iceoryx2 error: `e.get().downcast_ref::<LoanError>()`.
    pub fn get(&self) -> &(dyn std::error::Error + Send + Sync + 'static) {
        &*self.0
    }
}

impl fmt::Debug for IceoryxError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&*self.0, f)
    }
}

/// iceoryx2's `Display` is `Type::Variant`; the messages here keep the
/// variant alone (its `Debug`), as they always did.
impl fmt::Display for IceoryxError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&*self.0, f)
    }
}

impl PartialEq for IceoryxError {
    fn eq(&self, other: &Self) -> bool {
        self.0.to_string() == other.0.to_string()
    }
}

impl Eq for IceoryxError {}

impl fmt::Display for ClientError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidInstance(e) => write!(f, "{e}"),
            Self::ServerNotRunning { instance } => write!(
                f,
                "server not running on instance {instance} (start `encoder-estimator serve --instance {instance}`)"
            ),
            Self::AbiVersionMismatch {
                service,
                server,
                client,
            } => write!(
                f,
                "ABI version mismatch on {service}: server speaks v{server}, this client v{client} (rebuild the client against the server's encoder-estimator version)"
            ),
            Self::AxisCountMismatch { server, client } => write!(
                f,
                "axis count mismatch: the server serves {server} axes, this client expects {client} (start the server with `--axes {client}` or adapt the client)"
            ),
            Self::WrongSliceLength { expected, actual } => write!(
                f,
                "publish_slice got {actual} samples but this source publishes {expected} axes"
            ),
            Self::MalformedFrame { service, detail } => {
                write!(f, "malformed frame on {service}: {detail}")
            }
            Self::IncompatibleTypes { service } => write!(
                f,
                "incompatible types on service {service}: another process created it with a different layout (type names/sizes); stop the processes of the other ABI version or use another --instance"
            ),
            Self::IncompatibleQos { service, detail } => write!(
                f,
                "incompatible QoS on service {service}: another process created it with other limits ({detail}); open every service with encoder_estimator::ipc::qos"
            ),
            Self::PermissionDenied { service } => match foreign_iceoryx2_root() {
                Some(root) => write!(f, "permission denied on service {service}: {root}"),
                None => write!(
                    f,
                    "permission denied on service {service}: it belongs to another user (run client and server as the same user)"
                ),
            },
            Self::Interrupted => write!(f, "interrupted by a signal"),
            Self::Iceoryx {
                operation,
                service,
                error,
            } => write!(f, "iceoryx2 {operation} failed on {service}: {error}"),
        }
    }
}

/// iceoryx2's own directory (`/tmp/iceoryx2` by default) when it belongs to
/// another user than this process's: what a refusal then says, with the fix.
/// The common case is root: a root process ran an iceoryx2 program once, and
/// every ordinary user (LinuxCNC's, a service's) is refused from then on,
/// even a client and server of the same user (issue 37). Looked at when a
/// refusal is worded, never on a real-time path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ForeignIceoryx2Root {
    /// The directory.
    pub path: String,
    /// Its owner.
    pub owner_uid: u32,
    /// This process's effective uid.
    pub uid: u32,
}

impl fmt::Display for ForeignIceoryx2Root {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Self {
            path,
            owner_uid,
            uid,
        } = self;
        let who = if *owner_uid == 0 {
            "uid 0 (root: root once ran an iceoryx2 program on this machine)".to_owned()
        } else {
            format!("uid {owner_uid}")
        };
        write!(
            f,
            "iceoryx2's directory {path} belongs to {who}, not to this user (uid {uid}), so no process of this user can create its files there, even with a server of this same user. Fix: with no iceoryx2 process running, remove it (`sudo rm -rf {path}`): the next iceoryx2 program creates it again as its user's; or run the server and its clients as the same user as its owner, uid {owner_uid} (`encoder-estimator check` shows it as iceoryx2_root)"
        )
    }
}

/// [`ForeignIceoryx2Root`] if iceoryx2's directory exists and belongs to
/// another user than this process's (root itself is never refused).
pub fn foreign_iceoryx2_root() -> Option<ForeignIceoryx2Root> {
    use std::os::unix::fs::MetadataExt;
    let root = iceoryx2::config::Config::global_config()
        .global
        .root_path()
        .to_string();
    let path = root.trim_end_matches('/').to_owned();
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    let owner_uid = std::fs::metadata(&path).ok()?.uid();
    let c_path = std::ffi::CString::new(path.as_bytes()).ok()?;
    // SAFETY: a NUL-terminated path; faccessat only reads it. AT_EACCESS:
    // checked for the effective uid, the one iceoryx2 creates files as.
    let writable = unsafe {
        libc::faccessat(
            libc::AT_FDCWD,
            c_path.as_ptr(),
            libc::W_OK | libc::X_OK,
            libc::AT_EACCESS,
        )
    } == 0;
    (owner_uid != uid && uid != 0 && !writable).then_some(ForeignIceoryx2Root {
        path,
        owner_uid,
        uid,
    })
}

/// No `source()`: every message already says its cause's words (the
/// instance name's error, iceoryx2's), and the variant holds the cause, so a
/// chain printer that wraps a `ClientError` says each cause once.
impl std::error::Error for ClientError {}

impl From<InstanceNameError> for ClientError {
    fn from(e: InstanceNameError) -> Self {
        Self::InvalidInstance(e)
    }
}

/// What an iceoryx2 open-or-create failure means: for
/// `qos::open_else_create`'s next step (`Missing`: create it; `Busy`: open
/// again) and for a client ([`map_open_error`]).
#[derive(Debug)]
pub(crate) enum OpenFailure {
    /// The service does not exist.
    Missing,
    /// Another process is creating or removing it, or has just created it.
    Busy,
    /// Another layout (type names or sizes, or messaging pattern).
    Types,
    /// Other limits than ours.
    Qos,
    /// It belongs to another user.
    Permissions,
    /// Anything else.
    Other,
}

/// iceoryx2 open-or-create errors this crate maps to [`ClientError`].
pub(crate) trait OpenOrCreateError: std::error::Error + Send + Sync + 'static {
    /// Classifies the failure.
    fn classify(&self) -> OpenFailure;
}

impl OpenOrCreateError for PublishSubscribeOpenOrCreateError {
    fn classify(&self) -> OpenFailure {
        use PublishSubscribeCreateError as C;
        use PublishSubscribeOpenError as O;
        match self {
            Self::PublishSubscribeOpenError(O::DoesNotExist) => OpenFailure::Missing,
            Self::PublishSubscribeOpenError(O::HangsInCreation | O::IsMarkedForDestruction)
            | Self::PublishSubscribeCreateError(
                C::AlreadyExists | C::IsBeingCreatedByAnotherInstance,
            ) => OpenFailure::Busy,
            Self::PublishSubscribeOpenError(
                O::IncompatibleTypes | O::IncompatibleMessagingPattern,
            ) => OpenFailure::Types,
            Self::PublishSubscribeOpenError(
                O::DoesNotSupportRequestedMinBufferSize
                | O::DoesNotSupportRequestedMinHistorySize
                | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
                | O::DoesNotSupportRequestedAmountOfPublishers
                | O::DoesNotSupportRequestedAmountOfSubscribers
                | O::DoesNotSupportRequestedAmountOfNodes
                | O::IncompatibleOverflowBehavior
                | O::ExceedsMaxNumberOfNodes,
            ) => OpenFailure::Qos,
            Self::PublishSubscribeOpenError(O::InsufficientPermissions)
            | Self::PublishSubscribeCreateError(C::InsufficientPermissions) => {
                OpenFailure::Permissions
            }
            _ => OpenFailure::Other,
        }
    }
}

impl OpenOrCreateError for EventOpenOrCreateError {
    fn classify(&self) -> OpenFailure {
        use EventCreateError as C;
        use EventOpenError as O;
        match self {
            Self::EventOpenError(O::DoesNotExist) => OpenFailure::Missing,
            Self::EventOpenError(O::HangsInCreation | O::IsMarkedForDestruction)
            | Self::EventCreateError(C::AlreadyExists | C::IsBeingCreatedByAnotherInstance) => {
                OpenFailure::Busy
            }
            Self::EventOpenError(O::IncompatibleMessagingPattern) => OpenFailure::Types,
            Self::EventOpenError(
                O::DoesNotSupportRequestedAmountOfNotifiers
                | O::DoesNotSupportRequestedAmountOfListeners
                | O::DoesNotSupportRequestedMaxEventId
                | O::DoesNotSupportRequestedAmountOfNodes
                | O::ExceedsMaxNumberOfNodes
                | O::IncompatibleDeadline
                | O::IncompatibleNotifierCreatedEvent
                | O::IncompatibleNotifierDroppedEvent
                | O::IncompatibleNotifierDeadEvent,
            ) => OpenFailure::Qos,
            Self::EventOpenError(O::InsufficientPermissions)
            | Self::EventCreateError(C::InsufficientPermissions) => OpenFailure::Permissions,
            _ => OpenFailure::Other,
        }
    }
}

/// Maps an iceoryx2 open-or-create failure on `service` to a [`ClientError`].
pub(crate) fn map_open_error(service: &str, e: impl OpenOrCreateError) -> ClientError {
    let service = service.to_owned();
    match e.classify() {
        OpenFailure::Types => ClientError::IncompatibleTypes { service },
        OpenFailure::Qos => ClientError::IncompatibleQos {
            service,
            detail: format!("{e:?}"),
        },
        OpenFailure::Permissions => ClientError::PermissionDenied { service },
        OpenFailure::Missing | OpenFailure::Busy | OpenFailure::Other => ClientError::Iceoryx {
            operation: "open_or_create",
            service,
            error: IceoryxError::new(e),
        },
    }
}

pub(crate) fn iceoryx(
    operation: &'static str,
    service: &str,
    e: impl std::error::Error + Send + Sync + 'static,
) -> ClientError {
    ClientError::Iceoryx {
        operation,
        service: service.to_owned(),
        error: IceoryxError::new(e),
    }
}

/// Sets iceoryx2's log level from `IOX2_LOG_LEVEL`, or to `Error` when unset
/// (silences the "No config file was loaded" warning). Every constructor here calls it.
pub fn quiet_iceoryx2_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}
