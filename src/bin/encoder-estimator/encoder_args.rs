//! The simulated encoder's imperfections, one flag group shared by
//! `evaluate` and `source` (`EncoderErrors` in the library says what each
//! one does to the edges).

use clap::Args;
use encoder_estimator::encoder::{EncoderErrorField, EncoderErrors};

/// How the simulated encoder places its edges; every default is the ideal
/// encoder's (its four edges a line exactly a quarter line apart). Not with
/// `--replay`: a recording has its own encoder's counts.
#[derive(Debug, Clone, Args)]
pub struct EncoderArgs {
    /// A/B phase error of the simulated encoder, electrical degrees (B's
    /// edges late by it; datasheets allow ±10–45°, good optical encoders a
    /// few). |phase|, |duty| and |phase + duty| below 90.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "DEG",
        allow_negative_numbers = true,
        conflicts_with = "replay"
    )]
    pub phase_error_deg: f64,
    /// Duty-cycle error of the simulated encoder, electrical degrees (A and
    /// B high for 180° + it: their falling edges late by it).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "DEG",
        allow_negative_numbers = true,
        conflicts_with = "replay"
    )]
    pub duty_error_deg: f64,
    /// Once-per-revolution edge position error (a disc off-centre): its
    /// amplitude as a fraction of a line (one line = 4 counts), in [0, 1).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "LINES",
        conflicts_with = "replay"
    )]
    pub eccentricity_lines: f64,
    /// RMS jitter of each reported edge time, ns (Gaussian; the count still
    /// changes at the true edge).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "NS",
        conflicts_with = "replay"
    )]
    pub edge_jitter_ns: f64,
    /// Counts the decoder loses, per million edges crossed (a lasting error
    /// of one count each).
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "PPM",
        conflicts_with = "replay"
    )]
    pub missing_edges_ppm: f64,
    /// Counts the decoder counts twice, per million edges crossed.
    #[arg(
        long,
        default_value_t = 0.0,
        value_name = "PPM",
        conflicts_with = "replay"
    )]
    pub extra_edges_ppm: f64,
}

impl EncoderArgs {
    /// The library's description of these flags, checked: an error names the flag.
    pub fn errors(&self) -> anyhow::Result<EncoderErrors> {
        let errors = self.unchecked();
        if let Err(e) = errors.validate() {
            let flag = match e.field {
                EncoderErrorField::Phase => "--phase-error-deg",
                EncoderErrorField::Duty => "--duty-error-deg",
                EncoderErrorField::PhasePlusDuty => "--phase-error-deg + --duty-error-deg",
                EncoderErrorField::Eccentricity => "--eccentricity-lines",
                EncoderErrorField::Jitter => "--edge-jitter-ns",
                EncoderErrorField::Missing => "--missing-edges-ppm",
                EncoderErrorField::Extra => "--extra-edges-ppm",
            };
            anyhow::bail!("{flag} {}: {}", e.value, e.why);
        }
        Ok(errors)
    }

    /// The library's description of these flags, as given.
    fn unchecked(&self) -> EncoderErrors {
        EncoderErrors {
            phase_deg: self.phase_error_deg,
            duty_deg: self.duty_error_deg,
            eccentricity_lines: self.eccentricity_lines,
            jitter_ns: self.edge_jitter_ns,
            missing_ppm: self.missing_edges_ppm,
            extra_ppm: self.extra_edges_ppm,
        }
    }

    /// The `encoder` object of `--json`: the flags by their names.
    pub fn json(&self) -> serde_json::Value {
        let fields = self.fields().into_iter();
        serde_json::Value::Object(
            fields
                .map(|(name, v)| (name.to_owned(), v.into()))
                .collect(),
        )
    }

    /// `(flag name, value)` of every flag, for a command line that passes them on.
    pub fn fields(&self) -> [(&'static str, f64); 6] {
        [
            ("phase_error_deg", self.phase_error_deg),
            ("duty_error_deg", self.duty_error_deg),
            ("eccentricity_lines", self.eccentricity_lines),
            ("edge_jitter_ns", self.edge_jitter_ns),
            ("missing_edges_ppm", self.missing_edges_ppm),
            ("extra_edges_ppm", self.extra_edges_ppm),
        ]
    }
}
