//! Writing a recording step by step ([`Recorder`]): one MCAP chunk per step, handed to the
//! output in one `write_all` as soon as the step is complete (see the crate's documentation
//! on crash safety).

use crate::error::{mcap_err, RecordError, StepAt};
use crate::format::*;
use mcap::records::MessageHeader;
use murmur_runtime::clock::monotonic_ns;
use murmur_runtime::msg::{Command, DistMsg, FrameHeader, FrameLayout};
use murmur_runtime::sink::StepSink;
use murmur_runtime::transport::WorldPort;
use murmur_world::observation::STATUS_FAILED;
use murmur_world::StateView;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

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

/// Channel ids of the three per-step topics.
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
    error: Option<Arc<RecordError>>,
    written: Arc<AtomicU64>,
}

impl Recorder {
    /// Create (truncate) `path` and write the metadata chunk.
    pub fn create(path: &Path, meta: &Meta) -> Result<Self, RecordError> {
        let name = path.display().to_string();
        let file = std::fs::File::create(path).map_err(|source| RecordError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        Self::with_output(&name, Box::new(file), meta)
    }

    /// Write to any output; `name` is what errors call it.
    pub fn with_output(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, RecordError> {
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
        let json = serde_json::to_vec(meta).map_err(|source| RecordError::MetaJson {
            name: name.to_string(),
            source,
        })?;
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
    /// and the last step that is safely in it; the recorder refuses to write after one
    /// ([`RecordError::Failed`]: the same error again).
    pub fn end_step(&mut self) -> Result<(), RecordError> {
        if let Some(e) = &self.error {
            return Err(RecordError::Failed(Arc::clone(e)));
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
        if let Err(e) = result {
            let e = Arc::new(e.at(StepAt {
                step: h.step,
                last: self.last_step,
            }));
            self.error = Some(Arc::clone(&e));
            return Err(RecordError::Failed(e));
        }
        self.steps += 1;
        self.last_step = Some(h.step);
        Ok(())
    }

    fn write_step(&mut self, h: &FrameHeader) -> Result<(), RecordError> {
        let name = self.name.clone();
        let err = |what: &'static str| mcap_err(&name, what);
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| RecordError::Finished { name: name.clone() })?;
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
    pub fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(e) = self.error.take() {
            return Err(RecordError::Failed(e));
        }
        let name = self.name.clone();
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(mcap_err(&name, "finish"))?;
            let mut sink = w.into_inner().into_inner();
            sink.flush().map_err(|source| RecordError::Io {
                name: name.clone(),
                what: "write",
                at: None,
                source,
            })?;
        }
        Ok(self.steps)
    }
}

// Dropped unfinished (an error path of the run), the mcap writer's own drop writes its
// summary and StepBuffer's drop hands it to the file; after a failed write StepBuffer refuses
// to write anything more, so the file stays readable up to its last good step.

/// The world node's sink. The runtime's `StepSink` speaks text: errors go over as one line
/// ([`RecordError::one_line`]).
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
        Recorder::end_step(self).map_err(|e| e.one_line())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::Ending;
    use crate::testutil::*;
    use murmur_world::Vec2;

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
    fn a_full_disk_is_an_error_naming_the_file_and_what_was_written_stays_readable() {
        // Room for the metadata, two steps and part of the third.
        let probe = Shared::new(usize::MAX);
        let (_, ends, want) = record(probe, 4);
        let out = Shared::new(ends[2] as usize + 100);
        let mut w = world();
        let mut rec = Recorder::with_output("full.mcap", Box::new(out.clone()), &meta()).unwrap();
        let mut errors = Vec::new();
        for k in 0..4 {
            let h = murmur_runtime::world_node::header(&w, k, 0xabcd, false);
            rec.frame(&h, &w.view());
            for i in 0..3 {
                if k == 2 && i == 2 {
                    continue;
                }
                rec.command(&command(i, k), 6000 + k);
                rec.dist(&dist(i, k), 7000 + k);
            }
            if let Err(e) = rec.end_step() {
                errors.push(e.one_line());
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
            .expect("/dev/full is full")
            .one_line();
        assert!(
            e.contains("/dev/full") && e.contains("No space left"),
            "{e}"
        );
    }
}
