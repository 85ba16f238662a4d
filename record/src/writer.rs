//! Writing a recording step by step ([`Recorder`]): one MCAP chunk per step, handed to the
//! output in one `write_all` as soon as the step is complete (see the crate's documentation
//! on crash safety).
//!
//! A recorder made by [`Recorder::create`] (or [`Recorder::with_writer_thread`]) writes on a
//! thread of its own: the world's step only encodes its chunk into a reused buffer and sends
//! it down a bounded channel ([`QUEUED_STEPS`] chunks; a slower output holds the world back
//! there), and the thread writes the chunks in order. The metadata chunk is written before the
//! recorder is returned, so a file that cannot be written is an error at once; a later write
//! error is reported by the next [`Recorder::end_step`] or by [`Recorder::finish`], naming the
//! step that failed and the last one in the file. [`Recorder::with_output`] writes on the
//! caller's thread instead.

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
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;

/// Chunks a recorder's writer thread may have queued before the step that sends one more
/// waits.
pub const QUEUED_STEPS: usize = 64;

/// `Pipe::step` when the bytes being flushed are no step's (metadata, summary).
const NO_STEP: u64 = u64::MAX;

/// What the recorder, its step buffer and its writer thread share.
struct Pipe {
    name: String,
    /// Bytes handed to the output.
    written: AtomicU64,
    /// The step whose chunk the next flush hands over (NO_STEP: none).
    step: AtomicU64,
    /// Write on a thread from the next flush on (set once the metadata chunk is out).
    threaded: AtomicBool,
    /// The writer thread's first error (it writes nothing after one).
    error: OnceLock<Arc<RecordError>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

/// A chunk for the writer thread: its step (NO_STEP: none) and its bytes.
struct Job {
    step: u64,
    bytes: Vec<u8>,
}

/// Where a step buffer's bytes go.
enum Out {
    /// Written by the caller, in `flush`.
    Inline(Box<dyn Write + Send>),
    /// Sent to the writer thread; its emptied buffers come back on `free`.
    Thread {
        jobs: SyncSender<Job>,
        free: Receiver<Vec<u8>>,
    },
    /// Between the two (only while the thread starts).
    Gone,
}

/// The bytes under the mcap writer: collected in memory and handed to the output in one
/// `write_all` when the writer flushes (the end of each chunk).
struct StepBuffer {
    out: Out,
    buf: Vec<u8>,
    pipe: Arc<Pipe>,
    failed: bool,
}

impl StepBuffer {
    /// Move the output to a writer thread.
    fn start_thread(&mut self) {
        let Out::Inline(out) = std::mem::replace(&mut self.out, Out::Gone) else {
            return;
        };
        let (jobs, queue) = sync_channel::<Job>(QUEUED_STEPS);
        // Every job's buffer comes back, so this channel never holds more than the queue.
        let (give_back, free) = sync_channel::<Vec<u8>>(QUEUED_STEPS + 1);
        let pipe = Arc::clone(&self.pipe);
        let handle = std::thread::Builder::new()
            .name("murmur-record".into())
            .spawn(move || write_chunks(out, queue, give_back, &pipe))
            .expect("a thread starts");
        *self.pipe.thread.lock().expect("not poisoned") = Some(handle);
        self.out = Out::Thread { jobs, free };
    }
}

/// The writer thread: every chunk in order, until the recorder hangs up; after a failed
/// write it writes nothing more (and keeps taking chunks, so the sender never waits).
fn write_chunks(
    mut out: Box<dyn Write + Send>,
    queue: Receiver<Job>,
    give_back: SyncSender<Vec<u8>>,
    pipe: &Pipe,
) {
    let mut last: Option<u64> = None;
    let mut failed = false;
    for Job { step, mut bytes } in queue {
        if !failed {
            match out.write_all(&bytes).and_then(|()| out.flush()) {
                Ok(()) => {
                    pipe.written
                        .fetch_add(bytes.len() as u64, Ordering::Relaxed);
                    if step != NO_STEP {
                        last = Some(step);
                    }
                }
                Err(source) => {
                    failed = true;
                    let at = (step != NO_STEP).then_some(StepAt { step, last });
                    let _ = pipe.error.set(Arc::new(RecordError::Io {
                        name: pipe.name.clone(),
                        what: "write",
                        at,
                        source,
                    }));
                }
            }
        }
        bytes.clear();
        let _ = give_back.try_send(bytes);
    }
}

impl Write for StepBuffer {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        if self.failed || self.pipe.error.get().is_some() {
            return Err(std::io::Error::other("an earlier write failed"));
        }
        if matches!(self.out, Out::Inline(_)) && self.pipe.threaded.load(Ordering::Relaxed) {
            self.start_thread();
        }
        match &mut self.out {
            Out::Inline(out) => {
                if !self.buf.is_empty() {
                    if let Err(e) = out.write_all(&self.buf) {
                        self.failed = true;
                        return Err(e);
                    }
                    self.pipe
                        .written
                        .fetch_add(self.buf.len() as u64, Ordering::Relaxed);
                    self.buf.clear();
                }
                out.flush()
            }
            Out::Thread { jobs, free } => {
                if !self.buf.is_empty() {
                    let spare = free
                        .try_recv()
                        .unwrap_or_else(|_| Vec::with_capacity(self.buf.capacity()));
                    let job = Job {
                        step: self.pipe.step.load(Ordering::Relaxed),
                        bytes: std::mem::replace(&mut self.buf, spare),
                    };
                    if jobs.send(job).is_err() {
                        self.failed = true;
                        return Err(std::io::Error::other("the writer thread is gone"));
                    }
                }
                Ok(())
            }
            Out::Gone => Err(std::io::Error::other("no output")),
        }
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
    pipe: Arc<Pipe>,
}

impl Recorder {
    /// Create (truncate) `path` and write the metadata chunk; the steps are written on a
    /// thread ([`Self::with_writer_thread`]).
    pub fn create(path: &Path, meta: &Meta) -> Result<Self, RecordError> {
        let name = path.display().to_string();
        let file = std::fs::File::create(path).map_err(|source| RecordError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        Self::with_writer_thread(&name, Box::new(file), meta)
    }

    /// Write to any output, on the caller's thread: [`Self::end_step`] returns once its
    /// chunk is in the output. `name` is what errors call it.
    pub fn with_output(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, RecordError> {
        Self::start(name, out, meta, false)
    }

    /// Write to any output: the metadata chunk now, the steps on a thread of the recorder's
    /// (see the module's documentation). `name` is what errors call it.
    pub fn with_writer_thread(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, RecordError> {
        Self::start(name, out, meta, true)
    }

    fn start(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
        threaded: bool,
    ) -> Result<Self, RecordError> {
        let pipe = Arc::new(Pipe {
            name: name.to_string(),
            written: AtomicU64::new(0),
            step: AtomicU64::new(NO_STEP),
            threaded: AtomicBool::new(false),
            error: OnceLock::new(),
            thread: Mutex::new(None),
        });
        let sink = StepBuffer {
            out: Out::Inline(out),
            buf: Vec::with_capacity(1 << 16),
            pipe: Arc::clone(&pipe),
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
        // The metadata chunk is in the output: the steps may go to a thread.
        pipe.threaded.store(threaded, Ordering::Relaxed);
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
            pipe,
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

    /// Bytes handed to the output so far (by the writer thread, if there is one).
    pub fn bytes_written(&self) -> u64 {
        self.pipe.written.load(Ordering::Relaxed)
    }

    /// The recorder's first error, the writer thread's included.
    fn failure(&mut self) -> Option<Arc<RecordError>> {
        if self.error.is_none() {
            self.error = self.pipe.error.get().cloned();
        }
        self.error.clone()
    }

    /// Wait for the writer thread (if any) to write what it was sent; the recorder's
    /// `McapWriter` must be gone (it holds the sending end).
    fn join(&mut self) {
        let handle = self.pipe.thread.lock().expect("not poisoned").take();
        if let Some(h) = handle {
            let _ = h.join();
        }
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
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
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
        self.pipe.step.store(h.step, Ordering::Relaxed);
        let result = self.write_step(&h);
        self.pipe.step.store(NO_STEP, Ordering::Relaxed);
        self.commands.clear();
        self.dists.clear();
        if let Some(e) = self.failure() {
            // The writer thread failed (this step's error would only say so).
            return Err(RecordError::Failed(e));
        }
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

    /// End the file with the MCAP summary and footer (and wait for the writer thread to
    /// write everything). Returns the steps written.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
        }
        let name = self.name.clone();
        let result = match self.writer.take() {
            None => Ok(()),
            Some(mut w) => w.finish().map_err(mcap_err(&name, "finish")).and_then(|_| {
                let mut sink = w.into_inner().into_inner();
                sink.flush().map_err(|source| RecordError::Io {
                    name: name.clone(),
                    what: "write",
                    at: None,
                    source,
                })
            }),
        };
        // The sending end is gone with the mcap writer: the thread ends once it has written.
        self.join();
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
        }
        result.map(|()| self.steps)
    }
}

// Dropped unfinished (an error path of the run), the mcap writer's own drop writes its
// summary and StepBuffer's drop hands it to the file (or the writer thread, which the
// recorder's drop waits for); after a failed write nothing more is written, so the file stays
// readable up to its last good step.
impl Drop for Recorder {
    fn drop(&mut self) {
        drop(self.writer.take());
        self.join();
    }
}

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

    #[test]
    fn a_recording_written_on_a_thread_reads_back_the_same() {
        let out = Shared::new(usize::MAX);
        let (rec, _, want) = record_with(Recorder::with_writer_thread, out.clone(), 4);
        assert_eq!(rec.finish().unwrap(), 4);
        let bytes = out.get();
        let (r, steps) = read(&bytes).unwrap();
        assert_eq!(r.meta(), &meta());
        assert_eq!(steps, want);
        assert_eq!(r.ending(), Some(&Ending::Complete));
        // The same bytes as written on the caller's thread but for the metadata's time.
        let inline = Shared::new(usize::MAX);
        record(inline.clone(), 4).0.finish().unwrap();
        assert_eq!(inline.get().len(), bytes.len());
        // Dropped unfinished, it still hands every step to the file before it goes.
        let out = Shared::new(usize::MAX);
        drop(record_with(Recorder::with_writer_thread, out.clone(), 4).0);
        let (_, steps) = read(&out.get()).unwrap();
        assert_eq!(steps, want);
    }

    #[test]
    fn a_full_disk_under_the_writer_thread_is_reported_naming_the_step_and_the_file_stays_readable()
    {
        // Room for the metadata, two steps and part of the third.
        let probe = Shared::new(usize::MAX);
        let (_, ends, want) = record(probe, 4);
        let out = Shared::new(ends[2] as usize + 100);
        let (mut rec, _, _) = record_with(Recorder::with_writer_thread, out.clone(), 2);
        let mut w = world();
        w.step(&[Vec2::new(0.2, 0.0); 3]);
        w.step(&[Vec2::new(0.2, 0.0); 3]);
        // Steps 2 and 3 and the end: the error comes at one of them, or at the end.
        let mut errors = Vec::new();
        for k in 2..4 {
            let h = murmur_runtime::world_node::header(&w, k, 0xabcd, false);
            rec.frame(&h, &w.view());
            if let Err(e) = rec.end_step() {
                errors.push(e.one_line());
            }
            w.step(&[Vec2::new(0.2, 0.0); 3]);
        }
        if let Err(e) = rec.finish() {
            errors.push(e.one_line());
        }
        assert!(!errors.is_empty());
        for e in &errors {
            assert!(
                e.contains("test.mcap")
                    && e.contains("No space left on device")
                    && e.contains("at step 2; step 1 is the last one in the file"),
                "{e}"
            );
        }
        let (r, steps) = read(&out.get()).unwrap();
        assert_eq!(steps, want[..2]);
        assert!(matches!(r.ending(), Some(Ending::Truncated { .. })));
        // A file that cannot take the metadata is an error at once.
        let e = Recorder::with_writer_thread("none.mcap", Box::new(Shared::new(10)), &meta())
            .err()
            .expect("no room for the metadata")
            .one_line();
        assert!(
            e.contains("none.mcap") && e.contains("No space left"),
            "{e}"
        );
    }
}
