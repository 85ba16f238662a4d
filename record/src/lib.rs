//! murmur-record: recordings of murmur runs. Every step of a run in an MCAP file
//! (<https://mcap.dev>; Foxglove and the ROS tools read it), written so that a killed writer
//! leaves a file that reads up to its last complete step; and replay: [`verify()`] re-runs every
//! recorded decision, [`stats()`] summarizes the recorded latency.
//!
//! Modules: [`mod@format`] (names, schemas, metadata, the pod encoding), [`mod@view`] (the
//! view channels in Foxglove's schemas), `live` (feature `live`: the same over the Foxglove
//! WebSocket protocol), [`writer`]
//! ([`Recorder`]), [`reader`] ([`RecordingReader`], [`Ending`], [`Step`], [`open`]),
//! [`mod@verify`], [`mod@stats`]; errors are [`RecordError`]. The world node of `murmur-runtime`
//! writes through its `StepSink` trait, which [`Recorder`] implements; the runtime knows
//! nothing of this crate.
//!
//! # Format (`murmur-recording`, version 2)
//!
//! An MCAP file, uncompressed, one chunk per step. Topics:
//!
//! | topic | schema | encoding | one message per |
//! |---|---|---|---|
//! | `/murmur/meta` | `murmur.Meta.v2` (jsonschema) | `json` | recording (first chunk): [`Meta`] |
//! | `/murmur/frame` | `murmur.Frame.v1` | `murmur-pod-v1` | step: the [`FrameHeader`] then the frame's `[u32]` payload words ([`FrameLayout`]), the exact bytes the agents saw |
//! | `/murmur/command` | `murmur.Command.v1` | `murmur-pod-v1` | command the world took at that step ([`Command`]) |
//! | `/murmur/dist` | `murmur.DistMsg.v1` | `murmur-pod-v1` | distribution a robot published at that step ([`DistMsg`]) |
//! | `/murmur/view/…` | `foxglove.SceneUpdate`, `foxglove.PosesInFrame`, `foxglove.FrameTransforms` | `protobuf` | step, with a [`ViewScene`] (`--record-view scene`): the view channels of [`mod@view`], which Foxglove and Rerun draw |
//!
//! `murmur-pod-v1` is the message's own `#[repr(C)]` layout, little-endian, as
//! `runtime/include/murmur_msgs.h` declares it. Message times: a command's `log_time` is when the
//! world took it and its `publish_time` its `sent_ns`; a frame's both are its `stamp_ns`; a
//! distribution's `publish_time` is its `stamp_ns` and `log_time` when the world read it (all
//! CLOCK_MONOTONIC ns, written plus [`Meta::clock_offset_ns`] so that the file's log times
//! read as Unix time; the reader takes the offset off again). View messages have their
//! frame's times. A step's chunk holds exactly one frame message. The transport stamps
//! its own copy of a frame as it sends it; the recording takes that stamp from the commands,
//! which echo it (lock-step), or else the time just after the send (real time, in-process).
//! The metadata embeds the resolved scenario ([`Meta::resolved`]) and its fingerprint
//! ([`Meta::config_hash`], `murmur_runtime::fingerprint::config_hash`).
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
//! [`Recorder::create`] writes the steps' chunks on a thread of its own (the world's step only
//! encodes and sends; see [`writer`]): a killed process loses the chunks still queued (at most
//! [`writer::QUEUED_STEPS`]), and its file still reads up to the last complete step in it.
//!
//! Recording needs the agents' distributions, which the world does not otherwise see: see
//! `murmur_runtime::WorldPort::read_dist`.
//!
//! [`FrameHeader`]: murmur_runtime::msg::FrameHeader
//! [`FrameLayout`]: murmur_runtime::msg::FrameLayout
//! [`Command`]: murmur_runtime::msg::Command
//! [`DistMsg`]: murmur_runtime::msg::DistMsg

mod error;
pub mod format;
#[cfg(feature = "live")]
pub mod live;
pub mod reader;
pub mod stats;
#[cfg(test)]
mod testutil;
pub mod verify;
pub mod view;
pub mod writer;

pub use error::{RecordError, StepAt};
pub use format::{Meta, RunMode, ScenarioMeta, Transport};
pub use murmur_runtime::kind::how;
pub use reader::{open, About, Ending, RecordingReader, Stamped, Step};
pub use stats::{stats, StatsReport};
pub use verify::{verify, Mismatch, Skipped, VerifyReport};
pub use view::{ViewMode, ViewScene};
pub use writer::Recorder;
