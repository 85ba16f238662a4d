//! The format's names and records: format and version, topics, schemas, the metadata
//! ([`Meta`], [`ScenarioMeta`]) and the `murmur-pod-v1` encoding of the messages. The crate's
//! documentation describes the format as a whole.

pub use murmur_runtime::kind::{RunMode, Transport};
use murmur_runtime::msg::{Command, DistMsg, FrameHeader, FrameLayout, MSG_VERSION};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `Meta::format` of every murmur recording.
pub const FORMAT: &str = "murmur-recording";
/// `Meta::format_version` this code writes and reads. Version 2 embeds the resolved
/// scenario ([`Meta::resolved`]) and fingerprints it (the config hash of its canonical JSON);
/// version 1 recordings named a scenario file and are refused.
pub const FORMAT_VERSION: u32 = 2;
/// Message encoding of the Pod messages.
pub const POD_ENCODING: &str = "murmur-pod-v1";

pub const TOPIC_META: &str = "/murmur/meta";
pub const TOPIC_FRAME: &str = "/murmur/frame";
pub const TOPIC_COMMAND: &str = "/murmur/command";
pub const TOPIC_DIST: &str = "/murmur/dist";

pub const SCHEMA_META: &str = "murmur.Meta.v2";
pub const SCHEMA_FRAME: &str = "murmur.Frame.v1";
pub const SCHEMA_COMMAND: &str = "murmur.Command.v1";
pub const SCHEMA_DIST: &str = "murmur.DistMsg.v1";

pub(crate) const FRAME_SCHEMA_TEXT: &str = "murmur.FrameHeader.v1 (48 bytes, repr(C), little-endian: u32 version, \
u32 n_robots, u32 n_flocks, u32 config_hash, u64 step, f64 sim_time, u64 stamp_ns, u64 shutdown), then \
the payload as u32 words: p [n][2]f32, v [n][2]f32, lidar [n][32]f32, targets [flocks]{p [2]f32, v [2]f32}, \
flock [n]u16 and status [n]u8 each zero-padded to a word (runtime/include/murmur_msgs.h)";
pub(crate) const COMMAND_SCHEMA_TEXT: &str =
    "murmur.Command.v1 (56 bytes, repr(C), little-endian: u32 version, \
u32 robot, u64 step, [2]f32 accel, u64 frame_stamp_ns, u64 recv_ns, u64 decided_ns, u64 sent_ns)";
pub(crate) const DIST_SCHEMA_TEXT: &str =
    "murmur.DistMsg.v1 (544 bytes, repr(C), little-endian: u32 version, \
u32 robot, u64 step, u64 stamp_ns, [130]f32 probs)";
pub(crate) const META_JSON_SCHEMA: &str = r#"{"title":"murmur.Meta.v2","type":"object","required":["format","format_version","mode","transport","robots","scenario","resolved"]}"#;

/// How a run was given (the scenario flags), enough to rebuild its world and policies.
///
/// It repeats most of the root library's `RunSpec`, but not in its form: the faults here are
/// a map by setting name (`drop-burst`), `RunSpec`'s a struct of options, and these bytes are
/// the format's.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScenarioMeta {
    /// Built-in scenario name or TOML path, as given.
    pub scenario: String,
    pub robots: Option<usize>,
    pub obstacles: Option<usize>,
    pub seed: u64,
    pub steps: Option<u64>,
    pub policy: String,
    /// Fault flags given on the command line (`--drop` → `drop`, …), if any.
    #[serde(default)]
    pub faults: BTreeMap<String, f32>,
}

/// The recording's metadata record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub format_version: u32,
    pub murmur_version: String,
    pub mode: RunMode,
    pub transport: Transport,
    pub config_hash: u32,
    pub robots: usize,
    pub flocks: usize,
    /// Steps the run meant to do (real time: world ticks).
    pub planned_steps: u64,
    pub scenario: ScenarioMeta,
    /// The scenario the run was built from, every override applied (faults included): what
    /// replay rebuilds the run from, wherever the scenario file is and whatever it says now.
    /// Always there in this format version (None only before a reader has read the file).
    #[serde(default)]
    pub resolved: Option<murmur_world::Scenario>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_hz: Option<f64>,
    /// Wall clock (Unix ns) minus CLOCK_MONOTONIC when the recording started: every MCAP
    /// `log_time` and `publish_time` in the file is a CLOCK_MONOTONIC time plus this, so the
    /// tools' timelines read as Unix time. The stamps inside the messages stay CLOCK_MONOTONIC,
    /// and the reader ([`crate::Stamped`]) gives the CLOCK_MONOTONIC times back. None: a
    /// recording from before, whose log times are CLOCK_MONOTONIC.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clock_offset_ns: Option<u64>,
}

impl Meta {
    /// Metadata of the current format with the given run description.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        murmur_version: &str,
        mode: RunMode,
        transport: Transport,
        config_hash: u32,
        robots: usize,
        flocks: usize,
        planned_steps: u64,
        scenario: ScenarioMeta,
        resolved: Option<murmur_world::Scenario>,
    ) -> Self {
        Meta {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            murmur_version: murmur_version.into(),
            mode,
            transport,
            config_hash,
            robots,
            flocks,
            planned_steps,
            scenario,
            resolved,
            rate_hz: None,
            control_hz: None,
            clock_offset_ns: None,
        }
    }
}

/// Words of the [`FrameHeader`] at the start of a frame message.
pub(crate) const HEADER_WORDS: usize = std::mem::size_of::<FrameHeader>() / 4;

/// A frame message: its header and its payload words, checked against the header's layout.
/// Errors describe the message (the reader names the file and where).
pub(crate) fn decode_frame(data: &[u8]) -> Result<(FrameHeader, Vec<u32>), String> {
    let hl = std::mem::size_of::<FrameHeader>();
    if data.len() < hl {
        return Err(format!("a frame message of {} bytes", data.len()));
    }
    let h: FrameHeader = decode_pod(&data[..hl], "frame")?;
    let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
    if data.len() != hl + layout.bytes() {
        return Err(format!(
            "step {}: a frame of {} payload bytes, {} robots and {} flocks need {}",
            h.step,
            data.len() - hl,
            h.n_robots,
            h.n_flocks,
            layout.bytes()
        ));
    }
    let words: Vec<u32> = data[hl..]
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    // What `Step::view` relies on (flock ids in range, among others).
    layout
        .view(&words)
        .map_err(|e| format!("step {}: {e}", h.step))?;
    Ok((h, words))
}

/// A Pod message of its exact size and of this message version.
pub(crate) fn decode_pod<T: bytemuck::Pod + HasVersion>(
    data: &[u8],
    what: &str,
) -> Result<T, String> {
    if data.len() != std::mem::size_of::<T>() {
        return Err(format!(
            "a {what} message of {} bytes, expected {}",
            data.len(),
            std::mem::size_of::<T>()
        ));
    }
    let m: T = bytemuck::pod_read_unaligned(data);
    if m.version() != MSG_VERSION {
        return Err(format!(
            "a {what} of message version {}, this murmur reads {MSG_VERSION}",
            m.version()
        ));
    }
    Ok(m)
}

pub(crate) trait HasVersion {
    fn version(&self) -> u32;
}
impl HasVersion for Command {
    fn version(&self) -> u32 {
        self.version
    }
}
impl HasVersion for DistMsg {
    fn version(&self) -> u32 {
        self.version
    }
}
impl HasVersion for FrameHeader {
    fn version(&self) -> u32 {
        self.version
    }
}
