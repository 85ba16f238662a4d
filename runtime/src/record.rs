//! Recordings: every step of a run in an MCAP file (<https://mcap.dev>; Foxglove and the ROS
//! tools read it), written so that a killed writer leaves a file that reads up to its last
//! complete step.
//!
//! # Format (`murmur-recording`, version 1)
//!
//! An MCAP file, uncompressed, one chunk per step. Topics:
//!
//! | topic | schema | encoding | one message per |
//! |---|---|---|---|
//! | `/murmur/meta` | `murmur.Meta.v1` (jsonschema) | `json` | recording (first chunk): [`Meta`] |
//! | `/murmur/frame` | `murmur.Frame.v1` | `murmur-pod-v1` | step: the [`FrameHeader`] then the frame's `[u32]` payload words ([`FrameLayout`]), the exact bytes the agents saw |
//! | `/murmur/command` | `murmur.Command.v1` | `murmur-pod-v1` | command the world took at that step ([`Command`]) |
//! | `/murmur/dist` | `murmur.DistMsg.v1` | `murmur-pod-v1` | distribution a robot published at that step ([`DistMsg`]) |
//!
//! `murmur-pod-v1` is the message's own `#[repr(C)]` layout, little-endian, as
//! `runtime/include/murmur_msgs.h` declares it. Message times: a command's `log_time` is when the
//! world took it and its `publish_time` its `sent_ns`; a frame's both are its `stamp_ns`; a
//! distribution's `publish_time` is its `stamp_ns` and `log_time` when the world read it (all
//! CLOCK_MONOTONIC ns). A step's chunk holds exactly one frame message. The transport stamps
//! its own copy of a frame as it sends it; the recording takes that stamp from the commands,
//! which echo it (lock-step), or else the time just after the send (real time, in-process).
//!
//! # Crash safety
//!
//! The first chunk (schemas, channels, metadata) and then every step's chunk are written to the
//! file with one `write_all` each as soon as they are complete (no fsync: the data survives the
//! process, not the machine). A complete file ends with the usual MCAP summary and footer, so
//! indexed readers work; a file whose writer was killed has no summary, and
//! [`RecordingReader`] reads it linearly, record by record, checking each chunk's CRC, and says
//! how it ends ([`Ending`]) and which step was the last complete one. The `mcap` crate's own
//! readers stop such a file with `UnexpectedEof` and no word of where the good part ends, hence
//! the reader here.
//!
//! Recording needs the agents' distributions, which the world does not otherwise see: see
//! [`WorldPort::read_dist`].

use crate::clock::monotonic_ns;
use crate::msg::{Command, DistMsg, FrameHeader, FrameLayout, MSG_VERSION};
use crate::sink::StepSink;
use crate::transport::WorldPort;
use mcap::records::{op, MessageHeader, Record};
use murmur_world::observation::STATUS_FAILED;
use murmur_world::StateView;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::{Read, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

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

const FRAME_SCHEMA_TEXT: &str = "murmur.FrameHeader.v1 (48 bytes, repr(C), little-endian: u32 version, \
u32 n_robots, u32 n_flocks, u32 config_hash, u64 step, f64 sim_time, u64 stamp_ns, u64 shutdown), then \
the payload as u32 words: p [n][2]f32, v [n][2]f32, lidar [n][32]f32, targets [flocks]{p [2]f32, v [2]f32}, \
flock [n]u16 and status [n]u8 each zero-padded to a word (runtime/include/murmur_msgs.h)";
const COMMAND_SCHEMA_TEXT: &str =
    "murmur.Command.v1 (56 bytes, repr(C), little-endian: u32 version, \
u32 robot, u64 step, [2]f32 accel, u64 frame_stamp_ns, u64 recv_ns, u64 decided_ns, u64 sent_ns)";
const DIST_SCHEMA_TEXT: &str =
    "murmur.DistMsg.v1 (544 bytes, repr(C), little-endian: u32 version, \
u32 robot, u64 step, u64 stamp_ns, [130]f32 probs)";
const META_JSON_SCHEMA: &str = r#"{"title":"murmur.Meta.v2","type":"object","required":["format","format_version","mode","transport","robots","scenario","resolved"]}"#;

/// How the recorded run stepped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunMode {
    /// In-process (`murmur run`).
    #[default]
    Run,
    Lockstep,
    Realtime,
}

/// What carried the recorded run's messages.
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

impl From<crate::TransportKind> for Transport {
    fn from(t: crate::TransportKind) -> Self {
        match t {
            crate::TransportKind::Iceoryx2 => Transport::Iceoryx2,
            crate::TransportKind::Uds => Transport::Uds,
            crate::TransportKind::Threads => Transport::Threads,
            crate::TransportKind::Zenoh => Transport::Zenoh,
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

/// How a run was given (the scenario flags), enough to rebuild its world and policies.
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
    pub faults: std::collections::BTreeMap<String, f32>,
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
        }
    }
}

/// The bytes under the mcap writer: collected in memory and written to the output in one
/// `write_all` when the writer flushes (the end of each chunk).
struct StepBuffer {
    out: Box<dyn Write + Send>,
    buf: Vec<u8>,
    written: Arc<AtomicU64>,
    failed: bool,
}

impl Write for StepBuffer {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        if self.failed {
            return Err(std::io::Error::other("an earlier write failed"));
        }
        if !self.buf.is_empty() {
            if let Err(e) = self.out.write_all(&self.buf) {
                self.failed = true;
                return Err(e);
            }
            self.written
                .fetch_add(self.buf.len() as u64, Ordering::Relaxed);
            self.buf.clear();
        }
        self.out.flush()
    }
}

impl Drop for StepBuffer {
    fn drop(&mut self) {
        // What the mcap writer put here last (its summary, when it is dropped unfinished).
        let _ = self.flush();
    }
}

type McapWriter = mcap::Writer<mcap::write::NoSeek<StepBuffer>>;

/// Channel ids of the four topics.
#[derive(Clone, Copy)]
struct Channels {
    frame: u16,
    command: u16,
    dist: u16,
}

/// Writes a recording, step by step.
pub struct Recorder {
    name: String,
    writer: Option<McapWriter>,
    ch: Channels,
    mode_lockstep: bool,
    /// The current step's frame as words: 12 header words, then the payload.
    frame: Vec<u32>,
    has_frame: bool,
    commands: Vec<(Command, u64)>,
    dists: Vec<(DistMsg, u64)>,
    steps: u64,
    last_step: Option<u64>,
    error: Option<String>,
    written: Arc<AtomicU64>,
}

const HEADER_WORDS: usize = std::mem::size_of::<FrameHeader>() / 4;

fn mcap_err<'a>(name: &'a str, what: &str) -> impl Fn(mcap::McapError) -> String + 'a {
    let what = what.to_string();
    move |e| match e {
        mcap::McapError::Io(io) => format!("recording {name}: {what}: {io}"),
        e => format!("recording {name}: {what}: {e}"),
    }
}

impl Recorder {
    /// Create (truncate) `path` and write the metadata chunk.
    pub fn create(path: &Path, meta: &Meta) -> Result<Self, String> {
        let name = path.display().to_string();
        let file = std::fs::File::create(path)
            .map_err(|e| format!("recording {name}: cannot create: {e}"))?;
        Self::with_output(&name, Box::new(file), meta)
    }

    /// Write to any output; `name` is what errors call it.
    pub fn with_output(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, String> {
        let written = Arc::new(AtomicU64::new(0));
        let sink = StepBuffer {
            out,
            buf: Vec::with_capacity(1 << 16),
            written: Arc::clone(&written),
            failed: false,
        };
        let opts = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            // A chunk ends only when a step ends, however big the step.
            .chunk_size(None)
            // Chunks are built in memory and go out in one write each.
            .disable_seeking(true);
        let err = |what: &'static str| mcap_err(name, what);
        let mut w = opts
            .create(mcap::write::NoSeek::new(sink))
            .map_err(err("start"))?;
        let none = BTreeMap::new();
        let schema = |w: &mut McapWriter, n: &str, text: &str| {
            w.add_schema(n, POD_ENCODING, text.as_bytes())
        };
        let meta_schema = w
            .add_schema(SCHEMA_META, "jsonschema", META_JSON_SCHEMA.as_bytes())
            .map_err(err("schema"))?;
        let s_frame = schema(&mut w, SCHEMA_FRAME, FRAME_SCHEMA_TEXT).map_err(err("schema"))?;
        let s_cmd = schema(&mut w, SCHEMA_COMMAND, COMMAND_SCHEMA_TEXT).map_err(err("schema"))?;
        let s_dist = schema(&mut w, SCHEMA_DIST, DIST_SCHEMA_TEXT).map_err(err("schema"))?;
        let meta_ch = w
            .add_channel(meta_schema, TOPIC_META, "json", &none)
            .map_err(err("channel"))?;
        let ch = Channels {
            frame: w
                .add_channel(s_frame, TOPIC_FRAME, POD_ENCODING, &none)
                .map_err(err("channel"))?,
            command: w
                .add_channel(s_cmd, TOPIC_COMMAND, POD_ENCODING, &none)
                .map_err(err("channel"))?,
            dist: w
                .add_channel(s_dist, TOPIC_DIST, POD_ENCODING, &none)
                .map_err(err("channel"))?,
        };
        let json = serde_json::to_vec(meta).map_err(|e| format!("recording {name}: {e}"))?;
        let now = monotonic_ns();
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: meta_ch,
                sequence: 0,
                log_time: now,
                publish_time: now,
            },
            &json,
        )
        .map_err(err("metadata"))?;
        w.flush().map_err(err("write"))?;
        Ok(Recorder {
            name: name.to_string(),
            writer: Some(w),
            ch,
            mode_lockstep: meta.mode == RunMode::Lockstep,
            frame: Vec::new(),
            has_frame: false,
            commands: Vec::new(),
            dists: Vec::new(),
            steps: 0,
            last_step: None,
            error: None,
            written,
        })
    }

    /// The file (or output) name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Steps written so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Bytes handed to the output so far.
    pub fn bytes_written(&self) -> u64 {
        self.written.load(Ordering::Relaxed)
    }

    /// The frame of the current step (`header` and the state it carries). Commands and
    /// distributions may come before or after it (real time: the tick's commands come first).
    pub fn frame(&mut self, header: &FrameHeader, view: &StateView) {
        let layout = FrameLayout::new(header.n_robots as usize, header.n_flocks as usize);
        self.frame.resize(HEADER_WORDS + layout.words(), 0);
        let mut h = *header;
        if h.stamp_ns == 0 {
            // The port stamps its own copy as it sends; a command echoing the stamp corrects
            // this at the end of the step.
            h.stamp_ns = monotonic_ns();
        }
        bytemuck::cast_slice_mut::<u32, u8>(&mut self.frame[..HEADER_WORDS])
            .copy_from_slice(bytemuck::bytes_of(&h));
        layout.write(view, &mut self.frame[HEADER_WORDS..]);
        self.has_frame = true;
    }

    fn header(&self) -> FrameHeader {
        bytemuck::pod_read_unaligned(bytemuck::cast_slice(&self.frame[..HEADER_WORDS]))
    }

    /// A command of the current step, taken at `received_ns`.
    pub fn command(&mut self, cmd: &Command, received_ns: u64) {
        self.commands.push((*cmd, received_ns));
    }

    /// A distribution of the current step, read at `read_ns`.
    pub fn dist(&mut self, d: &DistMsg, read_ns: u64) {
        self.dists.push((*d, read_ns));
    }

    /// Write the current step as one chunk and hand it to the output. An error names the file
    /// and the last step that is safely in it; the recorder refuses to write after one.
    pub fn end_step(&mut self) -> Result<(), String> {
        if let Some(e) = &self.error {
            return Err(e.clone());
        }
        if !self.has_frame {
            self.commands.clear();
            self.dists.clear();
            return Ok(());
        }
        self.has_frame = false;
        let mut h = self.header();
        if let Some((c, _)) = self
            .commands
            .iter()
            .find(|(c, _)| c.step == h.step && c.frame_stamp_ns != 0)
        {
            h.stamp_ns = c.frame_stamp_ns;
            bytemuck::cast_slice_mut::<u32, u8>(&mut self.frame[..HEADER_WORDS])
                .copy_from_slice(bytemuck::bytes_of(&h));
        }
        self.commands.sort_by_key(|(c, _)| c.robot);
        self.dists.sort_by_key(|(d, _)| d.robot);
        let result = self.write_step(&h);
        self.commands.clear();
        self.dists.clear();
        if let Err(e) = &result {
            let last = match self.last_step {
                Some(k) => format!("step {k} is the last one in the file"),
                None => "no step is in the file".into(),
            };
            let msg = format!("{e} (at step {}; {last})", h.step);
            self.error = Some(msg.clone());
            return Err(msg);
        }
        self.steps += 1;
        self.last_step = Some(h.step);
        Ok(())
    }

    fn write_step(&mut self, h: &FrameHeader) -> Result<(), String> {
        let name = self.name.clone();
        let err = |what: &'static str| mcap_err(&name, what);
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| format!("recording {name}: already finished"))?;
        let seq = h.step as u32;
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: self.ch.frame,
                sequence: seq,
                log_time: h.stamp_ns,
                publish_time: h.stamp_ns,
            },
            bytemuck::cast_slice(&self.frame),
        )
        .map_err(err("write frame"))?;
        for (c, at) in &self.commands {
            w.write_to_known_channel(
                &MessageHeader {
                    channel_id: self.ch.command,
                    sequence: seq,
                    log_time: *at,
                    publish_time: if c.sent_ns != 0 { c.sent_ns } else { *at },
                },
                bytemuck::bytes_of(c),
            )
            .map_err(err("write command"))?;
        }
        for (d, at) in &self.dists {
            w.write_to_known_channel(
                &MessageHeader {
                    channel_id: self.ch.dist,
                    sequence: seq,
                    log_time: *at,
                    publish_time: if d.stamp_ns != 0 { d.stamp_ns } else { *at },
                },
                bytemuck::bytes_of(d),
            )
            .map_err(err("write distribution"))?;
        }
        w.flush().map_err(err("write"))
    }

    /// End the file with the MCAP summary and footer. Returns the steps written.
    pub fn finish(mut self) -> Result<u64, String> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        let name = self.name.clone();
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(mcap_err(&name, "finish"))?;
            let mut sink = w.into_inner().into_inner();
            sink.flush()
                .map_err(|e| format!("recording {name}: write: {e}"))?;
        }
        Ok(self.steps)
    }
}

// Dropped unfinished (an error path of the run), the mcap writer's own drop writes its
// summary and StepBuffer's drop hands it to the file; after a failed write StepBuffer refuses
// to write anything more, so the file stays readable up to its last good step.

impl StepSink for Recorder {
    fn restarted(&mut self, port: &mut dyn WorldPort) -> Result<(), String> {
        port.want_dists()
    }

    fn frame(&mut self, header: &FrameHeader, view: &StateView) -> Result<(), String> {
        Recorder::frame(self, header, view);
        Ok(())
    }

    fn command(&mut self, cmd: &Command, received_ns: u64) {
        Recorder::command(self, cmd, received_ns);
    }

    fn end_step(&mut self, port: &mut dyn WorldPort) -> Result<(), String> {
        if !self.has_frame {
            return Ok(());
        }
        let h = self.header();
        if self.mode_lockstep {
            // Every robot still alive at the frame; one that failed during the step may still
            // have published (its neighbours may read it next step).
            let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
            let alive: Vec<u32> = {
                let view = layout.view(&self.frame[HEADER_WORDS..])?;
                (0..h.n_robots)
                    .filter(|&i| view.status[i as usize] & STATUS_FAILED == 0)
                    .collect()
            };
            for i in alive {
                if let Some(d) = port.read_dist(i, Some(h.step))? {
                    let now = monotonic_ns();
                    self.dists.push((d, now));
                }
            }
        } else {
            // Real time: the newest distribution of each robot that sent a command this tick.
            let robots: Vec<u32> = self.commands.iter().map(|(c, _)| c.robot).collect();
            for i in robots {
                if self.dists.iter().any(|(d, _)| d.robot == i) {
                    continue;
                }
                if let Some(d) = port.read_dist(i, None)? {
                    let now = monotonic_ns();
                    self.dists.push((d, now));
                }
            }
        }
        Recorder::end_step(self)
    }
}

// ---------------------------------------------------------------------------------------------
// Reading

/// A message as recorded, with its MCAP times.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stamped<T> {
    pub msg: T,
    /// When the world took (command) or read (distribution) it.
    pub log_time: u64,
    pub publish_time: u64,
}

/// One recorded step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub header: FrameHeader,
    /// The frame payload ([`FrameLayout`] of `header.n_robots`, `header.n_flocks`).
    pub words: Vec<u32>,
    /// By robot id.
    pub commands: Vec<Stamped<Command>>,
    /// By robot id.
    pub dists: Vec<Stamped<DistMsg>>,
}

impl Step {
    pub fn layout(&self) -> FrameLayout {
        FrameLayout::new(self.header.n_robots as usize, self.header.n_flocks as usize)
    }

    /// The state the frame carries.
    pub fn view(&self) -> StateView<'_> {
        self.layout()
            .view(&self.words)
            .expect("checked when the step was read")
    }
}

/// How a recording ends.
#[derive(Clone, Debug, PartialEq)]
pub enum Ending {
    /// The data section ends properly (the writer finished the file).
    Complete,
    /// The file stops at a record boundary without the end of the data section: the writer
    /// stopped between two steps (killed, or the machine stopped).
    Unfinished { at: u64 },
    /// The file stops inside a record: the writer was cut off while writing.
    Truncated { at: u64 },
    /// A record is damaged (bad CRC, impossible length, unreadable record).
    Corrupt { at: u64, what: String },
}

/// Reads a recording linearly, step by step, tolerating a truncated tail.
pub struct RecordingReader {
    name: String,
    input: Box<dyn Read>,
    len: u64,
    pos: u64,
    meta: Meta,
    channels: HashMap<u16, Topic>,
    schemas: HashMap<u16, (String, String)>,
    pending: std::collections::VecDeque<Step>,
    ending: Option<Ending>,
    steps: u64,
    last_step: Option<u64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Topic {
    Meta,
    Frame,
    Command,
    Dist,
    Other,
}

/// What ended a read of one record.
enum Stop {
    /// Clean end of input at a record boundary.
    Eof,
    Truncated,
}

impl RecordingReader {
    /// Open `path` and read its metadata. Errors (missing file, not an MCAP file, not a murmur
    /// recording, another format version) are one line naming the file.
    pub fn open(path: &Path) -> Result<Self, String> {
        let name = path.display().to_string();
        let file =
            std::fs::File::open(path).map_err(|e| format!("recording {name}: cannot open: {e}"))?;
        let len = file
            .metadata()
            .map_err(|e| format!("recording {name}: {e}"))?
            .len();
        Self::from_reader(&name, Box::new(std::io::BufReader::new(file)), len)
    }

    /// Read from any input of `len` bytes; `name` is what messages call it.
    pub fn from_reader(name: &str, input: Box<dyn Read>, len: u64) -> Result<Self, String> {
        let mut r = RecordingReader {
            name: name.to_string(),
            input,
            len,
            pos: 0,
            meta: Meta::new(
                "",
                RunMode::default(),
                Transport::default(),
                0,
                0,
                0,
                0,
                ScenarioMeta::default(),
                None,
            ),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            pending: Default::default(),
            ending: None,
            steps: 0,
            last_step: None,
        };
        let not_mcap =
            || format!("recording {name}: not an MCAP file (no MCAP magic at the start)");
        let mut magic = [0u8; 8];
        if len < 8 || r.input.read_exact(&mut magic).is_err() || magic != mcap::MAGIC {
            return Err(not_mcap());
        }
        r.pos = 8;
        let mut meta = None;
        while meta.is_none() {
            match r.next_record() {
                Ok((opcode, body, _)) => {
                    if opcode == op::HEADER {
                        continue;
                    }
                    match r.absorb(opcode, &body) {
                        Ok(Absorbed::Meta(m)) => meta = Some(m),
                        Ok(Absorbed::Steps) if !r.pending.is_empty() => {
                            return Err(format!(
                                "recording {name}: a frame comes before the metadata (`{TOPIC_META}`)"
                            ))
                        }
                        Ok(_) => {}
                        Err(e) => return Err(format!("recording {name}: {e}")),
                    }
                }
                Err(Stop::Eof) | Err(Stop::Truncated) => {
                    return Err(format!(
                        "recording {name}: no murmur metadata (`{TOPIC_META}`): not a murmur recording, \
                         or cut off before its first chunk was complete"
                    ))
                }
            }
        }
        let meta = *meta.expect("loop ends with it");
        if meta.format != FORMAT {
            return Err(format!(
                "recording {name}: metadata format `{}`, expected `{FORMAT}`",
                meta.format
            ));
        }
        if meta.format_version != FORMAT_VERSION {
            return Err(format!(
                "recording {name}: format version {} (written by murmur {}); this murmur reads version {FORMAT_VERSION}",
                meta.format_version, meta.murmur_version
            ));
        }
        r.meta = meta;
        Ok(r)
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn meta(&self) -> &Meta {
        &self.meta
    }

    /// Complete steps read so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The step index of the last complete step read so far.
    pub fn last_step(&self) -> Option<u64> {
        self.last_step
    }

    /// How the file ended (None until [`Self::next_step`] has returned None).
    pub fn ending(&self) -> Option<&Ending> {
        self.ending.as_ref()
    }

    /// One line on how the recording ends, naming the file and the last good step.
    pub fn ending_message(&self) -> String {
        format!("recording {}: {}", self.name, self.ending_summary())
    }

    /// [`Self::ending_message`] without the file name.
    pub fn ending_summary(&self) -> String {
        let good = match self.last_step {
            Some(k) => format!("step {k} is the last complete step ({} steps)", self.steps),
            None => "no step is complete".to_string(),
        };
        match &self.ending {
            None => format!("not read to its end yet; {good}"),
            Some(Ending::Complete) => format!("complete, {good}"),
            Some(Ending::Unfinished { at }) => format!(
                "unfinished (ends at byte {at} between two records, no summary: the writer stopped); {good}"
            ),
            Some(Ending::Truncated { at }) => {
                format!("truncated inside a record at byte {at} (the writer was cut off); {good}")
            }
            Some(Ending::Corrupt { at, what }) => format!("corrupt at byte {at}: {what}; {good}"),
        }
    }

    /// The next complete step, or None at the end of the good part of the file (see
    /// [`Self::ending`]).
    pub fn next_step(&mut self) -> Option<Step> {
        loop {
            if let Some(s) = self.pending.pop_front() {
                self.steps += 1;
                self.last_step = Some(s.header.step);
                return Some(s);
            }
            if self.ending.is_some() {
                return None;
            }
            match self.next_record() {
                Ok((opcode, body, at)) => match self.absorb(opcode, &body) {
                    Ok(Absorbed::End) => self.ending = Some(Ending::Complete),
                    Ok(_) => {}
                    Err(what) => self.ending = Some(Ending::Corrupt { at, what }),
                },
                Err(Stop::Eof) => self.ending = Some(Ending::Unfinished { at: self.pos }),
                Err(Stop::Truncated) => self.ending = Some(Ending::Truncated { at: self.pos }),
            }
        }
    }

    /// One record: (opcode, body, offset of its opcode).
    fn next_record(&mut self) -> Result<(u8, Vec<u8>, u64), Stop> {
        let at = self.pos;
        if at == self.len {
            return Err(Stop::Eof);
        }
        let mut head = [0u8; 9];
        if self.len - at < 9 {
            return Err(Stop::Truncated);
        }
        self.input
            .read_exact(&mut head)
            .map_err(|_| Stop::Truncated)?;
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        self.pos += 9;
        if len > self.len - self.pos {
            return Err(Stop::Truncated);
        }
        let mut body = vec![0u8; len as usize];
        self.input
            .read_exact(&mut body)
            .map_err(|_| Stop::Truncated)?;
        self.pos += len;
        Ok((head[0], body, at))
    }

    /// Take one top-level record.
    fn absorb(&mut self, opcode: u8, body: &[u8]) -> Result<Absorbed, String> {
        match opcode {
            op::CHUNK => self.chunk(body),
            op::DATA_END | op::FOOTER => Ok(Absorbed::End),
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                let mut step = StepBuilder::default();
                let m = self.inner(opcode, body, &mut step)?;
                if step.frame.is_some() {
                    self.pending.push_back(step.build()?);
                    return Ok(Absorbed::Steps);
                }
                Ok(m.map_or(Absorbed::Nothing, |m| Absorbed::Meta(Box::new(m))))
            }
            // Header, message indexes, attachments, metadata, unknown records: not ours.
            _ => Ok(Absorbed::Nothing),
        }
    }

    fn chunk(&mut self, body: &[u8]) -> Result<Absorbed, String> {
        let (header, data) = match mcap::parse_record(op::CHUNK, body) {
            Ok(Record::Chunk { header, data }) => (header, data),
            Ok(_) => unreachable!("parse_record keeps the opcode"),
            Err(e) => return Err(format!("unreadable chunk: {e}")),
        };
        if !header.compression.is_empty() {
            return Err(format!(
                "a `{}`-compressed chunk (murmur writes and reads uncompressed chunks)",
                header.compression
            ));
        }
        if header.uncompressed_size != data.len() as u64 {
            return Err(format!(
                "chunk says {} bytes, holds {}",
                header.uncompressed_size,
                data.len()
            ));
        }
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(&data);
            if crc != header.uncompressed_crc {
                return Err(format!(
                    "chunk CRC mismatch (stored {:08x}, computed {crc:08x})",
                    header.uncompressed_crc
                ));
            }
        }
        let mut step = StepBuilder::default();
        let mut meta = None;
        let mut rest: &[u8] = &data;
        while !rest.is_empty() {
            if rest.len() < 9 {
                return Err("a record inside a chunk is cut short".into());
            }
            let opcode = rest[0];
            let len = u64::from_le_bytes(rest[1..9].try_into().expect("8 bytes"));
            if len > (rest.len() - 9) as u64 {
                return Err("a record inside a chunk is longer than the chunk".into());
            }
            let (rec, tail) = rest[9..].split_at(len as usize);
            if let Some(m) = self.inner(opcode, rec, &mut step)? {
                meta = Some(m);
            }
            rest = tail;
        }
        if step.frame.is_some() {
            if meta.is_some() {
                return Err("metadata and a frame in one chunk".into());
            }
            self.pending.push_back(step.build()?);
            return Ok(Absorbed::Steps);
        }
        if !step.commands.is_empty() || !step.dists.is_empty() {
            return Err("a chunk with commands or distributions but no frame".into());
        }
        Ok(meta.map_or(Absorbed::Nothing, |m| Absorbed::Meta(Box::new(m))))
    }

    /// A schema, channel or message record.
    fn inner(
        &mut self,
        opcode: u8,
        body: &[u8],
        step: &mut StepBuilder,
    ) -> Result<Option<Meta>, String> {
        let rec = match opcode {
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                mcap::parse_record(opcode, body).map_err(|e| format!("unreadable record: {e}"))?
            }
            _ => return Ok(None),
        };
        match rec {
            Record::Schema { header, .. } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                let topic = match c.topic.as_str() {
                    TOPIC_META => Topic::Meta,
                    TOPIC_FRAME => Topic::Frame,
                    TOPIC_COMMAND => Topic::Command,
                    TOPIC_DIST => Topic::Dist,
                    _ => Topic::Other,
                };
                let want = match topic {
                    Topic::Meta => Some((SCHEMA_META, "json")),
                    Topic::Frame => Some((SCHEMA_FRAME, POD_ENCODING)),
                    Topic::Command => Some((SCHEMA_COMMAND, POD_ENCODING)),
                    Topic::Dist => Some((SCHEMA_DIST, POD_ENCODING)),
                    Topic::Other => None,
                };
                if let Some((schema, encoding)) = want {
                    let got = self
                        .schemas
                        .get(&c.schema_id)
                        .map_or("(none)", |(n, _)| n.as_str());
                    if got != schema || c.message_encoding != encoding {
                        return Err(format!(
                            "topic `{}` has schema `{got}` and encoding `{}`; this murmur reads `{schema}` in `{encoding}`",
                            c.topic, c.message_encoding
                        ));
                    }
                }
                self.channels.insert(c.id, topic);
            }
            Record::Message { header, data } => {
                let topic = self.channels.get(&header.channel_id).copied();
                match topic {
                    None => {
                        return Err(format!(
                            "a message on channel {} that was never declared",
                            header.channel_id
                        ))
                    }
                    Some(Topic::Meta) => {
                        let m: Meta =
                            serde_json::from_slice(&data).map_err(|e| format!("metadata: {e}"))?;
                        return Ok(Some(m));
                    }
                    Some(Topic::Frame) => {
                        if step.frame.is_some() {
                            return Err("two frames in one chunk".into());
                        }
                        step.frame = Some(decode_frame(&data)?);
                    }
                    Some(Topic::Command) => step
                        .commands
                        .push(stamped(decode_pod::<Command>(&data, "command")?, &header)),
                    Some(Topic::Dist) => step.dists.push(stamped(
                        decode_pod::<DistMsg>(&data, "distribution")?,
                        &header,
                    )),
                    Some(Topic::Other) => {}
                }
            }
            _ => {}
        }
        Ok(None)
    }
}

fn stamped<T>(msg: T, h: &MessageHeader) -> Stamped<T> {
    Stamped {
        msg,
        log_time: h.log_time,
        publish_time: h.publish_time,
    }
}

enum Absorbed {
    Nothing,
    Meta(Box<Meta>),
    Steps,
    End,
}

#[derive(Default)]
struct StepBuilder {
    frame: Option<(FrameHeader, Vec<u32>)>,
    commands: Vec<Stamped<Command>>,
    dists: Vec<Stamped<DistMsg>>,
}

impl StepBuilder {
    fn build(self) -> Result<Step, String> {
        let (header, words) = self.frame.expect("called with a frame");
        let check = |what: &str, robot: u32| {
            if robot >= header.n_robots {
                Err(format!(
                    "step {}: a {what} of robot {robot}, the frame has {} robots",
                    header.step, header.n_robots
                ))
            } else {
                Ok(())
            }
        };
        for c in &self.commands {
            check("command", c.msg.robot)?;
        }
        for d in &self.dists {
            check("distribution", d.msg.robot)?;
        }
        Ok(Step {
            header,
            words,
            commands: self.commands,
            dists: self.dists,
        })
    }
}

fn decode_pod<T: bytemuck::Pod + HasVersion>(data: &[u8], what: &str) -> Result<T, String> {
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

trait HasVersion {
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

fn decode_frame(data: &[u8]) -> Result<(FrameHeader, Vec<u32>), String> {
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

impl fmt::Display for Ending {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Ending::Complete => f.write_str("complete"),
            Ending::Unfinished { .. } => f.write_str("unfinished"),
            Ending::Truncated { .. } => f.write_str("truncated"),
            Ending::Corrupt { .. } => f.write_str("corrupt"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::{Overrides, Scenario, Vec2, World};
    use std::io::Cursor;
    use std::sync::Mutex;

    /// An output the test can read back; fails with "disk full" after `limit` bytes.
    #[derive(Clone)]
    struct Shared {
        bytes: Arc<Mutex<Vec<u8>>>,
        limit: usize,
    }

    impl Shared {
        fn new(limit: usize) -> Self {
            Shared {
                bytes: Arc::default(),
                limit,
            }
        }
        fn get(&self) -> Vec<u8> {
            self.bytes.lock().unwrap().clone()
        }
    }

    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            let mut v = self.bytes.lock().unwrap();
            let room = self.limit.saturating_sub(v.len());
            if room == 0 {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            let n = room.min(b.len());
            v.extend_from_slice(&b[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn world() -> World {
        let mut s = Scenario::load("paper-grid").unwrap();
        s.apply(&Overrides {
            robots: Some(3),
            obstacles: Some(2),
            steps: Some(10),
        })
        .unwrap();
        s.build(5).unwrap()
    }

    fn meta() -> Meta {
        Meta::new(
            "test",
            RunMode::Lockstep,
            Transport::Iceoryx2,
            0xabcd,
            3,
            1,
            4,
            ScenarioMeta {
                scenario: "paper-grid".into(),
                robots: Some(3),
                obstacles: Some(2),
                seed: 5,
                steps: Some(4),
                policy: "olfati-saber".into(),
                faults: Default::default(),
            },
            None,
        )
    }

    fn command(i: u32, k: u64) -> Command {
        Command {
            version: MSG_VERSION,
            robot: i,
            step: k,
            accel: [0.1 * i as f32, -0.05 * k as f32],
            frame_stamp_ns: 1000 + k,
            recv_ns: 2000 + k,
            decided_ns: 3000 + k,
            sent_ns: 4000 + k,
        }
    }

    fn dist(i: u32, k: u64) -> DistMsg {
        let mut d = DistMsg {
            version: MSG_VERSION,
            robot: i,
            step: k,
            stamp_ns: 5000 + k,
            probs: [0.0; murmur_world::N_ACTIONS],
        };
        d.probs[(i as usize * 7 + k as usize) % murmur_world::N_ACTIONS] = 1.0;
        d
    }

    /// Record `steps` steps (robot 2 sends nothing at step 2); returns the recorder, the
    /// output, the offsets where each step's bytes end, and the steps as they should read.
    fn record(out: Shared, steps: u64) -> (Recorder, Vec<u64>, Vec<Step>) {
        let mut w = world();
        let mut rec = Recorder::with_output("test.mcap", Box::new(out), &meta()).unwrap();
        let mut ends = vec![rec.bytes_written()];
        let mut want = Vec::new();
        for k in 0..steps {
            let h = crate::world_node::header(&w, k, 0xabcd, false);
            rec.frame(&h, &w.view());
            let mut s = Step {
                header: FrameHeader {
                    stamp_ns: 1000 + k,
                    ..h
                },
                words: {
                    let l = FrameLayout::new(3, 1);
                    let mut v = vec![0; l.words()];
                    l.write(&w.view(), &mut v);
                    v
                },
                commands: vec![],
                dists: vec![],
            };
            for i in (0..3).rev() {
                if k == 2 && i == 2 {
                    continue;
                }
                rec.command(&command(i, k), 6000 + k);
                rec.dist(&dist(i, k), 7000 + k);
                s.commands.insert(
                    0,
                    Stamped {
                        msg: command(i, k),
                        log_time: 6000 + k,
                        publish_time: 4000 + k,
                    },
                );
                s.dists.insert(
                    0,
                    Stamped {
                        msg: dist(i, k),
                        log_time: 7000 + k,
                        publish_time: 5000 + k,
                    },
                );
            }
            rec.end_step().unwrap();
            ends.push(rec.bytes_written());
            want.push(s);
            w.step(&[Vec2::new(0.2, 0.0); 3]);
        }
        (rec, ends, want)
    }

    fn read(bytes: &[u8]) -> Result<(RecordingReader, Vec<Step>), String> {
        let mut r = RecordingReader::from_reader(
            "test.mcap",
            Box::new(Cursor::new(bytes.to_vec())),
            bytes.len() as u64,
        )?;
        let mut steps = Vec::new();
        while let Some(s) = r.next_step() {
            steps.push(s);
        }
        Ok((r, steps))
    }

    #[test]
    fn a_recording_round_trips_and_the_mcap_crate_reads_it() {
        let out = Shared::new(usize::MAX);
        let (rec, _, want) = record(out.clone(), 4);
        assert_eq!(rec.finish().unwrap(), 4);
        let bytes = out.get();
        let (r, steps) = read(&bytes).unwrap();
        assert_eq!(r.meta(), &meta());
        assert_eq!(steps, want);
        assert_eq!(r.ending(), Some(&Ending::Complete));
        assert_eq!((r.steps(), r.last_step()), (4, Some(3)));
        assert!(r
            .ending_message()
            .contains("complete, step 3 is the last complete step"));
        // Any MCAP reader: the official one sees every message and the summary.
        let n = mcap::MessageStream::new(&bytes).unwrap().count();
        assert_eq!(n, 1 + 4 + 2 * (3 + 3 + 2 + 3));
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.chunk_indexes.len(), 5);
        let topics: Vec<_> = summary.channels.values().map(|c| c.topic.clone()).collect();
        for t in [TOPIC_META, TOPIC_FRAME, TOPIC_COMMAND, TOPIC_DIST] {
            assert!(topics.iter().any(|x| x == t), "{t} in {topics:?}");
        }
    }

    #[test]
    fn a_cut_anywhere_in_the_last_step_keeps_every_step_before_it() {
        let out = Shared::new(usize::MAX);
        let (rec, ends, want) = record(out.clone(), 4);
        let unfinished = out.get();
        assert_eq!(unfinished.len() as u64, ends[4]);
        let (start, end) = (ends[3] as usize, ends[4] as usize);
        let chunk_len = u64::from_le_bytes(unfinished[start + 1..start + 9].try_into().unwrap());
        let chunk_end = start + 9 + chunk_len as usize;
        for cut in start..=end {
            let (r, steps) = read(&unfinished[..cut]).unwrap();
            let complete = if cut >= chunk_end { 4 } else { 3 };
            assert_eq!(steps, want[..complete], "cut at {cut}");
            let ending = r.ending().unwrap();
            // Unfinished where the cut falls between records (between steps, or between a
            // chunk and its message indexes), truncated inside one.
            assert!(
                matches!(ending, Ending::Unfinished { .. } | Ending::Truncated { .. })
                    && (cut != start && cut != end || matches!(ending, Ending::Unfinished { .. })),
                "cut at {cut}: {ending:?}"
            );
            let msg = r.ending_message();
            assert!(
                msg.contains("test.mcap")
                    && msg.contains(&format!("step {} is the last complete step", complete - 1)),
                "{msg}"
            );
        }
        // Why the reader is our own: the mcap crate's stream ends a cut file in an error,
        // without saying which step was the last complete one.
        let cut = &unfinished[..(start + end) / 2];
        let stream =
            mcap::MessageStream::new_with_options(cut, mcap::read::Options::IgnoreEndMagic.into())
                .unwrap();
        assert!(stream.into_iter().any(|m| m.is_err()));
        // The finished file cut anywhere after the last step still has every step.
        drop(rec); // an unfinished recorder writes its summary as it goes
        let finished = out.get();
        assert!(finished.len() > end);
        for cut in end..=finished.len() {
            let (_, steps) = read(&finished[..cut]).unwrap();
            assert_eq!(steps.len(), 4, "cut at {cut}");
        }
        // Cut inside the metadata chunk: no recording at all, said in one line.
        let rec_end = |at: usize| {
            at + 9 + u64::from_le_bytes(unfinished[at + 1..at + 9].try_into().unwrap()) as usize
        };
        let meta_chunk_end = rec_end(rec_end(8));
        for cut in [0, 5, 8, 20, meta_chunk_end - 1] {
            let e = read(&unfinished[..cut]).err().expect("an error");
            assert!(e.contains("test.mcap") && !e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn a_damaged_chunk_is_an_error_naming_the_last_good_step() {
        let out = Shared::new(usize::MAX);
        let (rec, ends, want) = record(out.clone(), 4);
        rec.finish().unwrap();
        let bytes = out.get();
        let start = ends[3] as usize;
        let chunk_len = u64::from_le_bytes(bytes[start + 1..start + 9].try_into().unwrap());
        // Opcode and length, then 40 bytes of chunk header (uncompressed), then the records.
        let data = start + 9 + 40..start + 9 + chunk_len as usize;
        for at in data {
            let mut bad = bytes.clone();
            bad[at] ^= 0x10;
            let (r, steps) = read(&bad).unwrap();
            assert_eq!(steps, want[..3], "flip at {at}");
            assert!(
                matches!(r.ending(), Some(Ending::Corrupt { .. })),
                "flip at {at}: {:?}",
                r.ending()
            );
            let msg = r.ending_message();
            assert!(
                msg.contains("test.mcap")
                    && msg.contains("CRC mismatch")
                    && msg.contains("step 2 is the last complete step"),
                "{msg}"
            );
        }
    }

    #[test]
    fn a_full_disk_is_an_error_naming_the_file_and_what_was_written_stays_readable() {
        // Room for the metadata, two steps and part of the third.
        let probe = Shared::new(usize::MAX);
        let (_, ends, want) = record(probe, 4);
        let out = Shared::new(ends[2] as usize + 100);
        let mut w = world();
        let mut rec = Recorder::with_output("full.mcap", Box::new(out.clone()), &meta()).unwrap();
        let mut errors = Vec::new();
        for k in 0..4 {
            let h = crate::world_node::header(&w, k, 0xabcd, false);
            rec.frame(&h, &w.view());
            for i in 0..3 {
                if k == 2 && i == 2 {
                    continue;
                }
                rec.command(&command(i, k), 6000 + k);
                rec.dist(&dist(i, k), 7000 + k);
            }
            if let Err(e) = rec.end_step() {
                errors.push(e);
            }
            w.step(&[Vec2::new(0.2, 0.0); 3]);
        }
        assert_eq!(errors.len(), 2, "{errors:?}");
        assert!(
            errors[0].contains("full.mcap")
                && errors[0].contains("No space left on device")
                && errors[0].contains("at step 2; step 1 is the last one in the file"),
            "{}",
            errors[0]
        );
        assert!(rec.finish().is_err());
        let (r, steps) = read(&out.get()).unwrap();
        assert_eq!(steps, want[..2]);
        assert!(matches!(r.ending(), Some(Ending::Truncated { .. })));

        let e = Recorder::create(Path::new("/dev/full"), &meta())
            .err()
            .expect("/dev/full is full");
        assert!(
            e.contains("/dev/full") && e.contains("No space left"),
            "{e}"
        );
    }

    #[test]
    fn bad_input_is_one_line_naming_the_file() {
        let e = RecordingReader::open(Path::new("/nonexistent/x.mcap"))
            .err()
            .unwrap();
        assert!(
            e.contains("/nonexistent/x.mcap") && e.contains("cannot open"),
            "{e}"
        );
        let e = read(b"hello, this is not an mcap file").err().unwrap();
        assert!(
            e.contains("test.mcap") && e.contains("not an MCAP file"),
            "{e}"
        );
        // An MCAP file, but not a murmur recording.
        let mut other = Vec::new();
        {
            let mut w = mcap::Writer::new(Cursor::new(&mut other)).unwrap();
            let ch = w
                .add_channel(0, "/camera", "raw", &BTreeMap::new())
                .unwrap();
            w.write_to_known_channel(
                &MessageHeader {
                    channel_id: ch,
                    sequence: 0,
                    log_time: 0,
                    publish_time: 0,
                },
                b"x",
            )
            .unwrap();
            w.finish().unwrap();
        }
        let e = read(&other).err().unwrap();
        assert!(e.contains("not a murmur recording"), "{e}");
        // Another format version.
        let out = Shared::new(usize::MAX);
        let mut m = meta();
        m.format_version = 99;
        Recorder::with_output("v99", Box::new(out.clone()), &m)
            .unwrap()
            .finish()
            .unwrap();
        let e = read(&out.get()).err().unwrap();
        assert!(e.contains("format version 99"), "{e}");
        assert!(!e.contains('\n'), "{e}");
    }
}
