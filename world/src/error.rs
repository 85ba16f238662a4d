//! The world's errors. Each names the field (or the file) it is about; where there is a cause
//! (an I/O error, a `[faults]` error) it is kept as the `source`, so a front end prints the
//! whole chain on one line (`murmur_policies::one_line`).

/// A value a world does not accept. The message names the field and the value
/// (`physics.dt must be ≤ 1 s, got 3`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct Invalid(pub String);

impl Invalid {
    /// The same with `prefix` in front of it (a field path: `params.` + `physics.dt …`).
    pub fn within(self, prefix: &str) -> Self {
        Invalid(format!("{prefix}{}", self.0))
    }
}

impl From<&str> for Invalid {
    fn from(s: &str) -> Self {
        Invalid(s.to_string())
    }
}

impl From<String> for Invalid {
    fn from(s: String) -> Self {
        Invalid(s)
    }
}

/// `Err(Invalid(format!(..)))`.
macro_rules! invalid {
    ($($t:tt)*) => {
        $crate::error::Invalid(format!($($t)*))
    };
}
pub(crate) use invalid;

/// An input file (scenario, weights, recording) that cannot be taken whole.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read")]
    Io(#[source] std::io::Error),
    #[error("is not a regular file")]
    NotAFile,
    #[error("is {len} bytes, more than the {max} any real one has")]
    TooLarge { len: u64, max: u64 },
    #[error("is more than the {max} bytes any real one has")]
    Grew { max: u64 },
    #[error("is not UTF-8 text (byte {valid_up_to})")]
    NotUtf8 { valid_up_to: usize },
}

/// A scenario that cannot be loaded, parsed, checked or built. Every variant says which
/// file (or built-in) it is about.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{source_name}")]
    Read {
        source_name: String,
        #[source]
        source: ReadError,
    },
    /// The TOML does not parse or does not fit the schema (`message` has line, column and
    /// the offending text).
    #[error("{source_name}: {message}")]
    Syntax {
        source_name: String,
        message: String,
    },
    /// A value is out of range or inconsistent, or the draw cannot be built.
    #[error("{source_name}")]
    Invalid {
        source_name: String,
        #[source]
        source: Invalid,
    },
    /// The scenario's `[faults]` table is wrong.
    #[error("{source_name}")]
    Faults {
        source_name: String,
        #[source]
        source: FaultError,
    },
    /// Neither a built-in scenario nor a file.
    #[error(
        "scenario `{name}`: unknown scenario (built-in: {builtin}; or give a path to a .toml file)"
    )]
    Unknown { name: String, builtin: String },
}

impl ScenarioError {
    /// The file (or built-in) the error is about.
    pub fn source_name(&self) -> &str {
        match self {
            ScenarioError::Read { source_name, .. }
            | ScenarioError::Syntax { source_name, .. }
            | ScenarioError::Invalid { source_name, .. }
            | ScenarioError::Faults { source_name, .. } => source_name,
            ScenarioError::Unknown { name, .. } => name,
        }
    }
}

/// A command-line override that does not fit the scenario; [`OverrideError::flag`] names the
/// flag that set it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OverrideError {
    #[error("--robots must be in 1..={max}, got {got}")]
    Robots { got: usize, max: usize },
    #[error(
        "--obstacles must be in 0..={most} (the scenario has {fixed} fixed obstacles), got {got}"
    )]
    Obstacles {
        got: usize,
        most: usize,
        fixed: usize,
    },
    #[error("--obstacles: scenario `{scenario}` has no random obstacles to set the count of")]
    NoRandomObstacles { scenario: String },
    #[error("--steps must be in 1..={max}, got {got}")]
    Steps { got: u64, max: u64 },
    #[error("{total} robots in all exceed the limit of {max}")]
    TooManyRobots { total: usize, max: usize },
    #[error(transparent)]
    Faults(#[from] FaultError),
}

impl OverrideError {
    /// The flag that set the offending value (`robots`, `obstacles`, `steps`), if one did.
    pub fn flag(&self) -> Option<&'static str> {
        match self {
            OverrideError::Robots { .. } | OverrideError::TooManyRobots { .. } => Some("robots"),
            OverrideError::Obstacles { .. } | OverrideError::NoRandomObstacles { .. } => {
                Some("obstacles")
            }
            OverrideError::Steps { .. } => Some("steps"),
            OverrideError::Faults(_) => None,
        }
    }
}

/// An error and its sources on one line, joined by ": " (what the CLI prints).
pub fn one_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts = vec![e.to_string()];
    let mut cur = e.source();
    while let Some(s) = cur {
        parts.push(s.to_string());
        cur = s.source();
    }
    parts.join(": ").replace('\n', " ")
}

/// [`one_line`] as a method: `err.one_line()`.
pub trait OneLine {
    fn one_line(&self) -> String;
}

impl<E: std::error::Error + 'static> OneLine for E {
    fn one_line(&self) -> String {
        one_line(self)
    }
}

/// A `[faults]` value out of its range; the field is named structurally (see
/// [`FaultError::field`]) so that a front end can name the flag that set it.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FaultError {
    #[error("faults.{field} must be in [{lo}, {hi}], got {value}")]
    OutOfRange {
        field: String,
        lo: f32,
        hi: f32,
        value: f32,
    },
    #[error("faults.kill[{index}].robot: robot {robot} does not exist ({robots} robots)")]
    NoSuchRobot {
        index: usize,
        robot: u32,
        robots: usize,
    },
}

impl FaultError {
    /// The offending field of `[faults]` (`drop`, `command_latency_ms`, `kill[0].robot`, …).
    pub fn field(&self) -> String {
        match self {
            FaultError::OutOfRange { field, .. } => field.clone(),
            FaultError::NoSuchRobot { index, .. } => format!("kill[{index}].robot"),
        }
    }
}
