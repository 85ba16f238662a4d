//! The crate's error. Every message names the recording (`recording FILE: …`) and is one
//! line; a variant with a cause keeps it as its `source` (a front end joins the chain with
//! ": ", as `murmur` does).

use std::path::PathBuf;
use std::sync::Arc;

/// Where a write failed: the step being written and the last step safely in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepAt {
    pub step: u64,
    /// The last step in the file (None: no step is).
    pub last: Option<u64>,
}

fn at_step(at: &Option<StepAt>) -> String {
    match at {
        None => String::new(),
        Some(StepAt { step, last }) => {
            let last = match last {
                Some(k) => format!("step {k} is the last one in the file"),
                None => "no step is in the file".into(),
            };
            format!(" (at step {step}; {last})")
        }
    }
}

/// "step K is the last complete step (N steps)", or that none is.
pub(crate) fn last_good(last_step: Option<u64>, steps: u64) -> String {
    match last_step {
        Some(k) => format!("step {k} is the last complete step ({steps} steps)"),
        None => "no step is complete".to_string(),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording {}: cannot create", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("recording {}: cannot open", path.display())]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Reading or writing the file (`what`: which part).
    #[error("recording {name}: {what}{}", at_step(at))]
    Io {
        name: String,
        what: &'static str,
        at: Option<StepAt>,
        #[source]
        source: std::io::Error,
    },
    /// The MCAP writer refused (`what`: which part).
    #[error("recording {name}: {what}{}", at_step(at))]
    Mcap {
        name: String,
        what: &'static str,
        at: Option<StepAt>,
        #[source]
        source: mcap::McapError,
    },
    /// The metadata would not encode.
    #[error("recording {name}: metadata")]
    MetaJson {
        name: String,
        #[source]
        source: serde_json::Error,
    },
    /// The recorder's first failure, repeated by every later call (it writes nothing after
    /// one).
    #[error(transparent)]
    Failed(Arc<RecordError>),
    #[error("recording {name}: already finished")]
    Finished { name: String },

    #[error("recording {name}: not an MCAP file (no MCAP magic at the start)")]
    NotMcap { name: String },
    #[error(
        "recording {name}: no murmur metadata (`{}`): not a murmur recording, or cut off before its first chunk was complete",
        crate::format::TOPIC_META
    )]
    NoMeta { name: String },
    #[error(
        "recording {name}: a frame comes before the metadata (`{}`)",
        crate::format::TOPIC_META
    )]
    FrameBeforeMeta { name: String },
    #[error(
        "recording {name}: metadata format `{format}`, expected `{}`",
        crate::format::FORMAT
    )]
    Format { name: String, format: String },
    #[error(
        "recording {name}: format version {version} (written by murmur {murmur_version}); this murmur reads version {}",
        crate::format::FORMAT_VERSION
    )]
    FormatVersion {
        name: String,
        version: u32,
        murmur_version: String,
    },
    /// A record before the metadata is not what the format says (`what`: how).
    #[error("recording {name}: {what}")]
    Invalid { name: String, what: String },
    /// A record is damaged (see [`crate::Ending::Corrupt`]); the steps before it are good.
    #[error("recording {name}: corrupt at byte {at}: {what}; {}", last_good(*last_step, *steps))]
    Corrupt {
        name: String,
        at: u64,
        what: String,
        last_step: Option<u64>,
        steps: u64,
    },

    #[error("recording {name}: no scenario in its metadata")]
    NoScenario { name: String },
    /// The metadata's run (embedded scenario, seed, policy) hashes to another fingerprint
    /// than the one recorded with it: the metadata was edited after it was written.
    #[error("recording {name}: its metadata (the embedded scenario, seed {seed} and policy `{}`) does not match the fingerprint it was recorded with (config hash {hash:08x}, recorded {recorded:08x}): it was changed after it was written", short(policy))]
    Fingerprint {
        name: String,
        seed: u64,
        policy: String,
        hash: u32,
        recorded: u32,
    },
    /// Not a regular file (a FIFO would block, a device never end).
    #[error("recording {}: is not a regular file", path.display())]
    NotAFile { path: std::path::PathBuf },
    #[error("recording {name}: {recorded} robots recorded, its scenario has {scenario}")]
    Robots {
        name: String,
        recorded: usize,
        scenario: usize,
    },
    #[error(
        "recording {name}: a real-time recording: each agent decided on its own clock from the newest frame and \
         distributions, which cannot be re-run exactly; `murmur replay --stats` reads it"
    )]
    Realtime { name: String },
    #[error("recording {name}: policy `{}`", short(policy))]
    Policy {
        name: String,
        policy: String,
        #[source]
        source: murmur_policies::Error,
    },
    #[error("recording {name}: step {step} follows step {}", previous)]
    StepOrder {
        name: String,
        step: u64,
        previous: u64,
    },
    #[error("recording {name}: step {step}'s frame is of another run ({robots} robots, config {config_hash:08x})")]
    ForeignFrame {
        name: String,
        step: u64,
        robots: u32,
        config_hash: u32,
    },
    /// Replay re-ran a decision and got other bits.
    #[error("recording {name}: {count} decision(s) differ from the re-run; first: robot {robot} at step {step}: {what}")]
    Mismatch {
        name: String,
        count: u64,
        robot: u32,
        step: u64,
        what: String,
    },
    #[error("recording {name}: no complete step to check")]
    NothingToCheck { name: String },
}

impl RecordError {
    /// A write error of the step `at` (an error that is not a write's is left as it is).
    pub(crate) fn at(mut self, step: StepAt) -> Self {
        if let RecordError::Io { at, .. } | RecordError::Mcap { at, .. } = &mut self {
            *at = Some(step);
        }
        self
    }

    /// The error and its sources on one line, joined by ": " (for callers that take text,
    /// like the runtime's `StepSink`).
    pub fn one_line(&self) -> String {
        murmur_policies::one_line(self)
    }
}

/// A closure that turns an MCAP error of part `what` into the error naming `name` (an I/O
/// error keeps the `io::Error` as its source).
pub(crate) fn mcap_err(name: &str, what: &'static str) -> impl Fn(mcap::McapError) -> RecordError {
    let name = name.to_string();
    move |e| match e {
        mcap::McapError::Io(source) => RecordError::Io {
            name: name.clone(),
            what,
            at: None,
            source,
        },
        source => RecordError::Mcap {
            name: name.clone(),
            what,
            at: None,
            source,
        },
    }
}

use murmur_policies::error::short;
