//! The runtime's error. Where a library below has a typed error (iceoryx2's, the operating
//! system's) it is kept as the `source`; `murmur_world::one_line` prints the chain.

/// What a transport, the world node or a process helper can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An iceoryx2 operation failed; `what` names it (`frame publisher`, `loan frame`).
    #[error("iceoryx2: {what}")]
    Ipc {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A zenoh operation failed. zenoh's errors are boxed strings that carry the source
    /// location of their origin; `detail` is that text without it.
    #[error("zenoh: {what}: {detail}")]
    Zenoh { what: String, detail: String },
    /// A system call (socket, file, mmap, futex, process) failed; `what` says on what.
    #[error("{what}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A peer's message does not decode, or does not fit the run.
    #[error("{0}")]
    Protocol(String),
    /// The other side of a channel has gone.
    #[error("{0}")]
    Disconnected(String),
    /// A wait ran out (a round of the floor, a peer that never said hello).
    #[error("{0}")]
    Timeout(String),
    /// A setting does not fit (robot count, CPU, a transport where it cannot run).
    #[error("{0}")]
    Config(String),
    /// A step sink (the recorder, the live view) failed; its error says where.
    #[error(transparent)]
    Sink(Box<dyn std::error::Error + Send + Sync>),
    /// The run id is another live run's.
    #[error(transparent)]
    Claim(#[from] ClaimError),
    /// Anything else, said in words (the run's state made it impossible to go on).
    #[error("{0}")]
    Failed(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error about `what`.
    pub fn io(what: impl std::fmt::Display, source: std::io::Error) -> Self {
        Error::Io {
            what: what.to_string(),
            source,
        }
    }

    /// A step sink's error.
    pub fn sink(source: impl std::error::Error + Send + Sync + 'static) -> Self {
        Error::Sink(Box::new(source))
    }
}

impl From<String> for Error {
    fn from(s: String) -> Self {
        Error::Failed(s)
    }
}

impl From<&str> for Error {
    fn from(s: &str) -> Self {
        Error::Failed(s.to_string())
    }
}

/// `Error::Failed(format!(..))`.
macro_rules! failed {
    ($($t:tt)*) => {
        $crate::error::Error::Failed(format!($($t)*))
    };
}
pub(crate) use failed;

/// `map_err(ipc("what"))`: an iceoryx2 error with what was being done.
pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(
    what: &str,
) -> impl Fn(E) -> Error + '_ {
    move |e| Error::Ipc {
        what: what.to_string(),
        source: Box::new(e),
    }
}

/// A name that is not one of the known ones (a transport, a view mode).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{got}` (known: {known})")]
pub struct UnknownName {
    pub what: &'static str,
    pub got: String,
    pub known: String,
}

/// Why a run id could not be claimed.
#[derive(Debug, thiserror::Error)]
pub enum ClaimError {
    #[error("run id `{run}` is in use by a live run{}", owner.map_or(String::new(), |p| format!(" (pid {p})")))]
    InUse { run: String, owner: Option<u32> },
    #[error("run id `{run}`: cannot claim `{}`", path.display())]
    Io {
        run: String,
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}
