//! The library's error. Every variant keeps its cause as a `source`, so a front end can
//! print the whole chain (the CLI joins it with ": " on one line).

use std::fmt;

/// A setting of a run, named as the CLI spells its flag (so a message says which flag to
/// fix); an embedder matches on the variant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Setting {
    Policy,
    Policies,
    Robots,
    RunId,
    Record,
    RecordView,
    ViewLidar,
    Live,
    KillAgents,
    AgentTimeout,
    StartupTimeout,
    FrameTimeout,
    RestartBackoff,
    RateHz,
    ControlHz,
    MaxCommandAge,
    Id,
    Listen,
    Connect,
    Transport,
    Suite,
    Floor,
    /// A fault override (`drop`, `drop-burst`, `latency-ms`, …).
    Fault(&'static str),
}

impl fmt::Display for Setting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            Setting::Policy => "policy",
            Setting::Policies => "policies",
            Setting::Robots => "robots",
            Setting::RunId => "run",
            Setting::Record => "record",
            Setting::RecordView => "record-view",
            Setting::ViewLidar => "view-lidar",
            Setting::Live => "live",
            Setting::KillAgents => "kill-agents",
            Setting::AgentTimeout => "agent-timeout",
            Setting::StartupTimeout => "startup-timeout",
            Setting::FrameTimeout => "frame-timeout",
            Setting::RestartBackoff => "restart-backoff",
            Setting::RateHz => "rate-hz",
            Setting::ControlHz => "control-hz",
            Setting::MaxCommandAge => "max-command-age",
            Setting::Id => "id",
            Setting::Listen => "listen",
            Setting::Connect => "connect",
            Setting::Transport => "transport",
            Setting::Suite => "suite",
            Setting::Floor => "floor",
            Setting::Fault(name) => name,
        };
        write!(f, "--{name}")
    }
}

/// A message without a further cause (the leaf of a chain).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Message(pub String);

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A setting's value is wrong; the source says how.
    #[error("{setting}")]
    Setting {
        setting: Setting,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(transparent)]
    Scenario(#[from] murmur_world::ScenarioError),
    /// Robots, obstacles or steps out of range ([`murmur_world::OverrideError::flag`] names
    /// the flag).
    #[error(transparent)]
    Overrides(#[from] murmur_world::OverrideError),
    /// The scenario's own `[faults]` table is wrong.
    #[error("{scenario}")]
    ScenarioFaults {
        scenario: String,
        #[source]
        source: murmur_world::FaultError,
    },
    #[error("unknown fault setting `{0}`")]
    UnknownFault(String),
    /// The swarm runtime failed (a transport, the world node).
    #[error(transparent)]
    Runtime(#[from] murmur_runtime::Error),
    /// An agent node failed.
    #[error(transparent)]
    Agent(#[from] murmur_agents::Error),
    /// A policy could not be made or a training run failed.
    #[error(transparent)]
    Policy(#[from] murmur_policies::Error),
    /// The run id is another live run's (or its claim could not be taken).
    #[error(transparent)]
    Claim(#[from] murmur_runtime::runs::ClaimError),
    /// A recording could not be written or read, or does not replay.
    #[error(transparent)]
    Recording(#[from] murmur_record::RecordError),
    /// A run ended early on request (SIGINT, SIGTERM, SIGQUIT, SIGHUP, or a cancelled token).
    #[error("interrupted: {0}")]
    Interrupted(String),
    /// Something with a context around its cause.
    #[error("{context}")]
    Context {
        context: String,
        #[source]
        source: Box<Error>,
    },
    /// A file or system call failed; a [`Context`] around it says on what.
    #[error(transparent)]
    Os(#[from] std::io::Error),
    /// JSON could not be read or written; a [`Context`] around it says which.
    #[error(transparent)]
    Serde(#[from] serde_json::Error),
    /// A figure could not be drawn or written.
    #[error("figure {}", path.display())]
    Figure {
        path: std::path::PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("{0}")]
    Other(String),
}

impl Error {
    /// `setting` is wrong: `message` says how.
    pub fn setting(setting: Setting, message: impl Into<String>) -> Self {
        Error::Setting {
            setting,
            source: Box::new(Message(message.into())),
        }
    }

    /// `setting` is wrong: `source` says how.
    pub fn bad(setting: Setting, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        Error::Setting {
            setting,
            source: Box::new(source),
        }
    }

    /// This error with `context` in front of it.
    pub fn context(self, context: impl Into<String>) -> Self {
        Error::Context {
            context: context.into(),
            source: Box::new(self),
        }
    }
}

/// A context in front of an error, as `anyhow::Context` puts it (the cause stays the source).
pub trait Context<T> {
    fn context(self, context: impl Into<String>) -> Result<T>;
    fn with_context<S: Into<String>>(self, context: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.map_err(|e| e.into().context(context))
    }

    fn with_context<S: Into<String>>(self, context: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| e.into().context(context()))
    }
}

/// An [`Error::Other`] from a format string.
macro_rules! err {
    ($($t:tt)*) => {
        $crate::error::Error::Other(format!($($t)*))
    };
}
pub(crate) use err;

/// `bail!`, for the library's [`Error::Other`].
macro_rules! fail {
    ($($t:tt)*) => {
        return Err($crate::error::Error::Other(format!($($t)*)))
    };
}
pub(crate) use fail;

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An error and its sources on one line, joined by ": " (what the CLI prints).
pub use murmur_policies::one_line;
