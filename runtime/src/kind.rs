//! What kind of run a run is: how it stepped ([`RunMode`]) and what carried its messages
//! ([`Transport`]). A recording names both in its metadata (the serde names below are
//! part of the recording format).

use crate::TransportKind;
use serde::{Deserialize, Serialize};
use std::fmt;

/// How a run stepped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunMode {
    /// In-process (`murmur run`).
    #[default]
    Run,
    Lockstep,
    Realtime,
}

/// What carried a run's messages.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// No transport: the in-process simulator.
    #[default]
    #[serde(rename = "in-process")]
    InProcess,
    Iceoryx2,
    Uds,
    Threads,
    Zenoh,
}

impl RunMode {
    pub fn name(self) -> &'static str {
        match self {
            RunMode::Run => "run",
            RunMode::Lockstep => "lockstep",
            RunMode::Realtime => "realtime",
        }
    }
}

impl From<TransportKind> for Transport {
    fn from(t: TransportKind) -> Self {
        match t {
            TransportKind::Iceoryx2 => Transport::Iceoryx2,
            TransportKind::Uds => Transport::Uds,
            TransportKind::Threads => Transport::Threads,
            TransportKind::Zenoh => Transport::Zenoh,
        }
    }
}

impl Transport {
    pub fn name(self) -> &'static str {
        match self {
            Transport::InProcess => "in-process",
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
            Transport::Threads => "threads",
            Transport::Zenoh => "zenoh",
        }
    }
}

impl fmt::Display for RunMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl fmt::Display for Transport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// "in-process run", "lockstep over uds", ...
pub fn how(mode: RunMode, transport: Transport) -> String {
    if mode == RunMode::Run {
        "in-process run".into()
    } else {
        format!("{mode} over {transport}")
    }
}
