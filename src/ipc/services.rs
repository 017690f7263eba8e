//! Service names of an instance.

/// The iceoryx2 service names of one server instance (`encoder-estimator/<instance>/...`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// `[AxisSample]` + `SampleHeader`, published by the encoder source.
    pub samples: String,
    /// Event, notified by the source after each sample frame.
    pub samples_ready: String,
    /// `[AxisEstimate]` + `EstimateHeader`, published by the server.
    pub estimates: String,
    /// Event, notified by the server after each estimate frame.
    pub estimates_ready: String,
    /// `LoopStats`, published by the server once a second.
    pub stats: String,
    /// Request-response: `ControlRequest` → `ControlResponse`, served by the server.
    pub control: String,
}

/// Longest instance name accepted (keeps every service name within iceoryx2's 255 bytes).
pub const MAX_INSTANCE_LEN: usize = 200;

/// Why an instance name was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceNameError(pub String);

impl core::fmt::Display for InstanceNameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "invalid instance name `{}`: use 1..={MAX_INSTANCE_LEN} ASCII letters, digits, '-', '_' or '.'",
            self.0
        )
    }
}

impl std::error::Error for InstanceNameError {}

impl ServiceNames {
    /// The names for `instance` (1..=200 ASCII letters, digits, `-`, `_`, `.`).
    ///
    /// ```
    /// let names = encoder_estimator::ipc::services::ServiceNames::new("default").unwrap();
    /// assert_eq!(names.samples, "encoder-estimator/default/samples");
    /// ```
    pub fn new(instance: &str) -> Result<Self, InstanceNameError> {
        let ok = !instance.is_empty()
            && instance.len() <= MAX_INSTANCE_LEN
            && instance
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'));
        if !ok {
            return Err(InstanceNameError(instance.to_owned()));
        }
        let base = format!("encoder-estimator/{instance}");
        Ok(Self {
            samples: format!("{base}/samples"),
            samples_ready: format!("{base}/samples-ready"),
            control: format!("{base}/control"),
            estimates: format!("{base}/estimates"),
            estimates_ready: format!("{base}/estimates-ready"),
            stats: format!("{base}/stats"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_names_every_service() {
        let sut = ServiceNames::new("bench-1").unwrap();
        assert_eq!(sut.samples_ready, "encoder-estimator/bench-1/samples-ready");
        assert_eq!(sut.estimates, "encoder-estimator/bench-1/estimates");
        assert_eq!(
            sut.estimates_ready,
            "encoder-estimator/bench-1/estimates-ready"
        );
        assert_eq!(sut.stats, "encoder-estimator/bench-1/stats");
    }

    #[test]
    fn new_with_bad_instance_fails() {
        for bad in ["", "a/b", "white space", &"x".repeat(201)] {
            assert!(ServiceNames::new(bad).is_err(), "{bad:?}");
        }
    }
}
