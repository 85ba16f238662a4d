//! The policies' error. A cause (an I/O error, a weights file's, a scenario's) is kept as the
//! `source`; [`one_line`] prints the whole chain (`checkpoint `D`: No such file or directory`).

use std::fmt::Display;

pub use murmur_world::{one_line, OneLine};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Neither a built-in policy, a shipped network nor a weights file.
    #[error(
        "unknown policy `{}` (known: {known}, or a path to a .safetensors weights file)",
        short(name)
    )]
    UnknownPolicy { name: String, known: String },
    #[error(transparent)]
    Weights(#[from] crate::nn::io::WeightsError),
    /// A value of a network, training or policy configuration, or of a file's contents, does
    /// not fit; the message names the field.
    #[error("{0}")]
    Invalid(String),
    /// A file of a training run (curve, checkpoint, replay buffer) could not be written or
    /// read: `what` names it.
    #[error("{what}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Scenario(#[from] murmur_world::ScenarioError),
    #[error(transparent)]
    World(#[from] murmur_world::Invalid),
    #[error(transparent)]
    Faults(#[from] murmur_world::FaultError),
    #[error(transparent)]
    Override(#[from] murmur_world::OverrideError),
    /// The packed network could not be placed where the caller wanted it (a run's shared
    /// segment).
    #[error("shared weights")]
    WeightsHome(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// Something with a context around its cause.
    #[error("{context}")]
    Context {
        context: String,
        #[source]
        source: Box<Error>,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A name as an error shows it: at most 200 characters (a name read from a hostile file may
/// be megabytes long).
pub fn short(s: &str) -> String {
    match s.char_indices().nth(200) {
        Some((i, _)) => format!("{}… ({} bytes)", &s[..i], s.len()),
        None => s.to_string(),
    }
}

impl Error {
    /// This error with `context` in front of it.
    pub fn context(self, context: impl Display) -> Self {
        Error::Context {
            context: context.to_string(),
            source: Box::new(self),
        }
    }

    /// An I/O error about `what` (a file named as a message names it).
    pub fn io(what: impl Display, source: std::io::Error) -> Self {
        Error::Io {
            what: what.to_string(),
            source,
        }
    }
}

impl From<String> for Error {
    fn from(s: String) -> Self {
        Error::Invalid(s)
    }
}

impl From<&str> for Error {
    fn from(s: &str) -> Self {
        Error::Invalid(s.to_string())
    }
}

/// `Error::Invalid(format!(..))`.
macro_rules! invalid {
    ($($t:tt)*) => {
        $crate::error::Error::Invalid(format!($($t)*))
    };
}
pub(crate) use invalid;
