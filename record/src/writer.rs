//! Writing a recording step by step ([`Recorder`]): one MCAP chunk per step, handed to the
//! output in one `write_all` as soon as the step is complete (see the crate's documentation
//! on crash safety), with the view channels ([`crate::view`]) in the same chunk when the
//! recorder has a [`ViewScene`].
//!
//! A recorder made by [`Recorder::create`] (or [`Recorder::with_writer_thread`]) encodes and
//! writes on a thread of its own: the world's step only copies its frame, commands and
//! distributions into reused buffers and sends them down a bounded channel ([`QUEUED_STEPS`]
//! steps; a slower output holds the world back there), and the thread builds each step's
//! chunk (the view messages too) and writes the chunks in order. The metadata chunk is written
//! before the recorder is returned, so a file that cannot be written is an error at once; a
//! later error is reported by the next [`Recorder::end_step`] or by [`Recorder::finish`],
//! naming the step that failed and the last one in the file. [`Recorder::with_output`] writes
//! on the caller's thread instead.
//!
//! Log times: every message's MCAP `log_time` and `publish_time` is its CLOCK_MONOTONIC time
//! plus [`Meta::clock_offset_ns`] (wall clock minus CLOCK_MONOTONIC when the recorder
//! started), so they read as Unix time; the stamps inside the messages stay CLOCK_MONOTONIC,
//! and the reader gives the CLOCK_MONOTONIC times back.

use crate::error::{mcap_err, RecordError, StepAt};
use crate::format::*;
use crate::view::{self, ViewScene};
use foxglove::messages::{FrameTransforms, PosesInFrame, SceneUpdate};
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
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;

/// Steps a recorder's writer thread may have queued before the step that sends one more
/// waits.
pub const QUEUED_STEPS: usize = 64;

/// `Pipe::step` when the bytes being flushed are no step's (metadata, summary); `Pipe::last`
/// before the first step.
const NO_STEP: u64 = u64::MAX;

/// Wall clock (Unix ns) minus CLOCK_MONOTONIC now.
pub fn clock_offset_now() -> u64 {
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    wall.saturating_sub(monotonic_ns())
}

/// What the recorder, its encoder and its output share.
struct Pipe {
    name: String,
    /// Bytes handed to the output.
    written: AtomicU64,
    /// The step whose chunk the next flush hands over (NO_STEP: none).
    step: AtomicU64,
    /// The last step in the output (NO_STEP: none).
    last: AtomicU64,
    /// The first error (nothing is written after one).
    error: OnceLock<Arc<RecordError>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl Pipe {
    fn fail(&self, e: RecordError) -> Arc<RecordError> {
        let _ = self.error.set(Arc::new(e));
        Arc::clone(self.error.get().expect("just set"))
    }
}

/// The bytes under the mcap writer: collected in memory and handed to the output in one
/// `write_all` when the writer flushes (the end of each chunk).
struct StepBuffer {
    out: Box<dyn Write + Send>,
    buf: Vec<u8>,
    pipe: Arc<Pipe>,
    failed: bool,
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
        if self.buf.is_empty() {
            return Ok(());
        }
        match self
            .out
            .write_all(&self.buf)
            .and_then(|()| self.out.flush())
        {
            Ok(()) => {
                self.pipe
                    .written
                    .fetch_add(self.buf.len() as u64, Ordering::Relaxed);
                self.buf.clear();
                Ok(())
            }
            Err(source) => {
                self.failed = true;
                let step = self.pipe.step.load(Ordering::Relaxed);
                let last = self.pipe.last.load(Ordering::Relaxed);
                let at = (step != NO_STEP).then_some(StepAt {
                    step,
                    last: (last != NO_STEP).then_some(last),
                });
                let e = std::io::Error::new(source.kind(), source.to_string());
                self.pipe.fail(RecordError::Io {
                    name: self.pipe.name.clone(),
                    what: "write",
                    at,
                    source,
                });
                Err(e)
            }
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

/// The view channels of a recording and what they draw.
struct ViewOut {
    scene: ViewScene,
    scene_ch: u16,
    obstacles_ch: u16,
    tf_ch: u16,
    /// By flock.
    poses_ch: Vec<u16>,
    obstacles_written: bool,
    buf: Vec<u8>,
}

/// One step as the world handed it over: the frame as words (12 header words, then the
/// payload), its commands and distributions with the times the world took them.
#[derive(Default)]
struct StepData {
    frame: Vec<u32>,
    commands: Vec<(Command, u64)>,
    dists: Vec<(DistMsg, u64)>,
}

impl StepData {
    fn header(&self) -> FrameHeader {
        bytemuck::pod_read_unaligned(bytemuck::cast_slice(&self.frame[..HEADER_WORDS]))
    }
}

/// Builds the steps' chunks and hands them to the output (on the caller's thread or the
/// recorder's writer thread).
struct Encoder {
    name: String,
    writer: McapWriter,
    ch: Channels,
    view: Option<ViewOut>,
    /// Added to every CLOCK_MONOTONIC time to make a log time.
    offset: u64,
    pipe: Arc<Pipe>,
    last: Option<u64>,
}

impl Encoder {
    /// Write one step's chunk; the first error (this step's or an earlier one) comes back.
    fn write(&mut self, s: &StepData) -> Result<(), Arc<RecordError>> {
        if let Some(e) = self.pipe.error.get() {
            return Err(Arc::clone(e));
        }
        let h = s.header();
        self.pipe.step.store(h.step, Ordering::Relaxed);
        let result = self.write_step(&h, s);
        self.pipe.step.store(NO_STEP, Ordering::Relaxed);
        if let Some(e) = self.pipe.error.get() {
            // The output failed (this step's error would only say so).
            return Err(Arc::clone(e));
        }
        match result {
            Ok(()) => {
                self.last = Some(h.step);
                self.pipe.last.store(h.step, Ordering::Relaxed);
                Ok(())
            }
            Err(e) => Err(self.pipe.fail(e.at(StepAt {
                step: h.step,
                last: self.last,
            }))),
        }
    }

    fn write_step(&mut self, h: &FrameHeader, s: &StepData) -> Result<(), RecordError> {
        let name = self.name.clone();
        let err = |what: &'static str| mcap_err(&name, what);
        let w = &mut self.writer;
        let off = |t: u64| t.saturating_add(self.offset);
        let seq = h.step as u32;
        let at = |channel_id: u16, log: u64, publish: u64| MessageHeader {
            channel_id,
            sequence: seq,
            log_time: off(log),
            publish_time: off(publish),
        };
        w.write_to_known_channel(
            &at(self.ch.frame, h.stamp_ns, h.stamp_ns),
            bytemuck::cast_slice(&s.frame),
        )
        .map_err(err("write frame"))?;
        for (c, t) in &s.commands {
            let publish = if c.sent_ns != 0 { c.sent_ns } else { *t };
            w.write_to_known_channel(&at(self.ch.command, *t, publish), bytemuck::bytes_of(c))
                .map_err(err("write command"))?;
        }
        for (d, t) in &s.dists {
            let publish = if d.stamp_ns != 0 { d.stamp_ns } else { *t };
            w.write_to_known_channel(&at(self.ch.dist, *t, publish), bytemuck::bytes_of(d))
                .map_err(err("write distribution"))?;
        }
        if let Some(v) = &mut self.view {
            let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
            // The frame was checked where it was made (or read); a frame that does not view
            // has no view messages.
            if let Ok(state) = layout.view(&s.frame[HEADER_WORDS..]) {
                let put = |w: &mut McapWriter, ch: u16, buf: &[u8]| {
                    w.write_to_known_channel(&at(ch, h.stamp_ns, h.stamp_ns), buf)
                        .map_err(err("write view"))
                };
                if !v.obstacles_written {
                    view::encode(&v.scene.obstacles(h.stamp_ns), &mut v.buf);
                    put(w, v.obstacles_ch, &v.buf)?;
                    v.obstacles_written = true;
                }
                let sv = v.scene.step(h, &state);
                view::encode(&sv.scene, &mut v.buf);
                put(w, v.scene_ch, &v.buf)?;
                for (p, ch) in sv.poses.iter().zip(&v.poses_ch) {
                    view::encode(p, &mut v.buf);
                    put(w, *ch, &v.buf)?;
                }
                view::encode(&sv.tf, &mut v.buf);
                put(w, v.tf_ch, &v.buf)?;
            }
        }
        w.flush().map_err(err("write"))
    }

    /// End the file with the MCAP summary and footer.
    fn finish(mut self) -> Result<(), Arc<RecordError>> {
        if let Some(e) = self.pipe.error.get() {
            return Err(Arc::clone(e));
        }
        let name = self.name.clone();
        let result = self
            .writer
            .finish()
            .map_err(mcap_err(&name, "finish"))
            .map(|_| ());
        drop(self.writer.into_inner());
        if let Some(e) = self.pipe.error.get() {
            return Err(Arc::clone(e));
        }
        result.map_err(|e| self.pipe.fail(e))
    }
}

/// Where the recorder's steps go.
enum Backend {
    /// Encoded and written by the caller, in `end_step`.
    Inline(Box<Encoder>),
    /// Sent to the writer thread; its emptied buffers come back on `free`.
    Thread {
        jobs: SyncSender<StepData>,
        free: Receiver<StepData>,
    },
    /// Finished.
    Done,
}

/// The writer thread: every step in order, until the recorder hangs up, then the summary;
/// after an error it writes nothing more (and keeps taking steps, so the sender never waits).
fn encode_steps(mut enc: Encoder, queue: Receiver<StepData>, give_back: SyncSender<StepData>) {
    for mut s in queue {
        let _ = enc.write(&s);
        s.commands.clear();
        s.dists.clear();
        let _ = give_back.try_send(s);
    }
    let _ = enc.finish();
}

/// Writes a recording, step by step.
pub struct Recorder {
    name: String,
    backend: Backend,
    mode_lockstep: bool,
    /// The current step.
    cur: StepData,
    has_frame: bool,
    steps: u64,
    last_step: Option<u64>,
    error: Option<Arc<RecordError>>,
    pipe: Arc<Pipe>,
}

impl Recorder {
    /// Create (truncate) `path` and write the metadata chunk; the steps are encoded and
    /// written on a thread ([`Self::with_writer_thread`]). With `view`, the steps' chunks
    /// also hold the view channels ([`crate::view`]).
    pub fn create(path: &Path, meta: &Meta, view: Option<ViewScene>) -> Result<Self, RecordError> {
        let name = path.display().to_string();
        let file = std::fs::File::create(path).map_err(|source| RecordError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        Self::with_options(&name, Box::new(file), meta, true, view)
    }

    /// Write to any output, on the caller's thread: [`Self::end_step`] returns once its
    /// chunk is in the output. `name` is what errors call it.
    pub fn with_output(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, RecordError> {
        Self::with_options(name, out, meta, false, None)
    }

    /// Write to any output: the metadata chunk now, the steps on a thread of the recorder's
    /// (see the module's documentation). `name` is what errors call it.
    pub fn with_writer_thread(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
    ) -> Result<Self, RecordError> {
        Self::with_options(name, out, meta, true, None)
    }

    /// Write to any output, on a writer thread (`threaded`) or the caller's, with the view
    /// channels of `view` (if any). A `meta` without [`Meta::clock_offset_ns`] gets the
    /// offset of now.
    pub fn with_options(
        name: &str,
        out: Box<dyn Write + Send>,
        meta: &Meta,
        threaded: bool,
        view: Option<ViewScene>,
    ) -> Result<Self, RecordError> {
        let pipe = Arc::new(Pipe {
            name: name.to_string(),
            written: AtomicU64::new(0),
            step: AtomicU64::new(NO_STEP),
            last: AtomicU64::new(NO_STEP),
            error: OnceLock::new(),
            thread: Mutex::new(None),
        });
        let sink = StepBuffer {
            out,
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
        let view = match view {
            None => None,
            Some(scene) => {
                let add = |w: &mut McapWriter, (n, e, d): (String, String, Vec<u8>)| {
                    w.add_schema(&n, &e, &d).map_err(err("schema"))
                };
                let s_scene = add(&mut w, view::schema::<SceneUpdate>())?;
                let s_poses = add(&mut w, view::schema::<PosesInFrame>())?;
                let s_tf = add(&mut w, view::schema::<FrameTransforms>())?;
                let chan = |w: &mut McapWriter, s: u16, topic: &str| {
                    w.add_channel(s, topic, "protobuf", &none)
                        .map_err(err("channel"))
                };
                let scene_ch = chan(&mut w, s_scene, view::TOPIC_SCENE)?;
                let obstacles_ch = chan(&mut w, s_scene, view::TOPIC_OBSTACLES)?;
                let tf_ch = chan(&mut w, s_tf, view::TOPIC_TF)?;
                let poses_ch = (0..scene.flocks())
                    .map(|f| chan(&mut w, s_poses, &view::topic_poses(f)))
                    .collect::<Result<Vec<_>, _>>()?;
                Some(ViewOut {
                    scene,
                    scene_ch,
                    obstacles_ch,
                    tf_ch,
                    poses_ch,
                    obstacles_written: false,
                    buf: Vec::new(),
                })
            }
        };
        let mut meta = meta.clone();
        let offset = *meta.clock_offset_ns.get_or_insert_with(clock_offset_now);
        let json = serde_json::to_vec(&meta).map_err(|source| RecordError::MetaJson {
            name: name.to_string(),
            source,
        })?;
        let now = monotonic_ns().saturating_add(offset);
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
        if let Some(e) = pipe.error.get() {
            return Err(RecordError::Failed(Arc::clone(e)));
        }
        let enc = Encoder {
            name: name.to_string(),
            writer: w,
            ch,
            view,
            offset,
            pipe: Arc::clone(&pipe),
            last: None,
        };
        // The metadata chunk is in the output: the steps may go to a thread.
        let backend = if threaded {
            let (jobs, queue) = sync_channel::<StepData>(QUEUED_STEPS);
            // Every job's buffers come back, so this channel never holds more than the queue.
            let (give_back, free) = sync_channel::<StepData>(QUEUED_STEPS + 1);
            let handle = std::thread::Builder::new()
                .name("murmur-record".into())
                .spawn(move || encode_steps(enc, queue, give_back))
                .map_err(|source| RecordError::Io {
                    name: name.to_string(),
                    what: "start the writer thread",
                    at: None,
                    source,
                })?;
            *pipe.thread.lock().expect("not poisoned") = Some(handle);
            Backend::Thread { jobs, free }
        } else {
            Backend::Inline(Box::new(enc))
        };
        Ok(Recorder {
            name: name.to_string(),
            backend,
            mode_lockstep: meta.mode == RunMode::Lockstep,
            cur: StepData::default(),
            has_frame: false,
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

    /// Steps written so far (handed to the writer thread, if there is one).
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

    /// Wait for the writer thread (if any) to write what it was sent and the summary; the
    /// sending end must be gone.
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
        self.cur.frame.resize(HEADER_WORDS + layout.words(), 0);
        self.set_header(header);
        layout.write(view, &mut self.cur.frame[HEADER_WORDS..]);
        self.has_frame = true;
    }

    /// The frame of the current step as its payload words ([`FrameLayout`] of the
    /// header's robots and flocks; a recorded step's [`crate::Step::words`]).
    pub fn frame_words(&mut self, header: &FrameHeader, words: &[u32]) {
        self.cur.frame.clear();
        self.cur.frame.resize(HEADER_WORDS, 0);
        self.cur.frame.extend_from_slice(words);
        self.set_header(header);
        self.has_frame = true;
    }

    fn set_header(&mut self, header: &FrameHeader) {
        let mut h = *header;
        if h.stamp_ns == 0 {
            // The port stamps its own copy as it sends; a command echoing the stamp corrects
            // this at the end of the step.
            h.stamp_ns = monotonic_ns();
        }
        bytemuck::cast_slice_mut::<u32, u8>(&mut self.cur.frame[..HEADER_WORDS])
            .copy_from_slice(bytemuck::bytes_of(&h));
    }

    fn header(&self) -> FrameHeader {
        self.cur.header()
    }

    /// A command of the current step, taken at `received_ns`.
    pub fn command(&mut self, cmd: &Command, received_ns: u64) {
        self.cur.commands.push((*cmd, received_ns));
    }

    /// A distribution of the current step, read at `read_ns`.
    pub fn dist(&mut self, d: &DistMsg, read_ns: u64) {
        self.cur.dists.push((*d, read_ns));
    }

    /// Write the current step as one chunk and hand it to the output (or to the writer
    /// thread). An error names the file and the last step that is safely in it; the recorder
    /// refuses to write after one ([`RecordError::Failed`]: the same error again).
    pub fn end_step(&mut self) -> Result<(), RecordError> {
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
        }
        if !self.has_frame {
            self.cur.commands.clear();
            self.cur.dists.clear();
            return Ok(());
        }
        self.has_frame = false;
        let h = self.header();
        if let Some((c, _)) = self
            .cur
            .commands
            .iter()
            .find(|(c, _)| c.step == h.step && c.frame_stamp_ns != 0)
        {
            let h = FrameHeader {
                stamp_ns: c.frame_stamp_ns,
                ..h
            };
            self.set_header(&h);
        }
        self.cur.commands.sort_by_key(|(c, _)| c.robot);
        self.cur.dists.sort_by_key(|(d, _)| d.robot);
        let result = match &mut self.backend {
            Backend::Inline(enc) => {
                let r = enc.write(&self.cur);
                self.cur.commands.clear();
                self.cur.dists.clear();
                r
            }
            Backend::Thread { jobs, free } => {
                let spare = free.try_recv().unwrap_or_default();
                let job = std::mem::replace(&mut self.cur, spare);
                match jobs.send(job) {
                    Ok(()) => Ok(()),
                    // The thread is gone only after an error (or a panic).
                    Err(_) => Err(self.failure().unwrap_or_else(|| {
                        self.pipe.fail(RecordError::Io {
                            name: self.name.clone(),
                            what: "write",
                            at: Some(StepAt {
                                step: h.step,
                                last: self.last_step,
                            }),
                            source: std::io::Error::other("the writer thread is gone"),
                        })
                    })),
                }
            }
            Backend::Done => {
                return Err(RecordError::Finished {
                    name: self.name.clone(),
                })
            }
        };
        if let Err(e) = result {
            self.error = Some(Arc::clone(&e));
            return Err(RecordError::Failed(e));
        }
        self.steps += 1;
        self.last_step = Some(h.step);
        Ok(())
    }

    /// End the file with the MCAP summary and footer (and wait for the writer thread to
    /// write everything). Returns the steps written.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
        }
        self.close();
        if let Some(e) = self.failure() {
            return Err(RecordError::Failed(e));
        }
        Ok(self.steps)
    }

    /// Write the summary (or have the writer thread write it) and wait for the thread.
    fn close(&mut self) {
        match std::mem::replace(&mut self.backend, Backend::Done) {
            Backend::Inline(enc) => {
                let _ = enc.finish();
            }
            Backend::Thread { jobs, free } => {
                // The thread writes what it has, then the summary, and ends.
                drop(jobs);
                drop(free);
                self.join();
            }
            Backend::Done => {}
        }
    }
}

// Dropped unfinished (an error path of the run), the recorder still writes the summary (or
// has the writer thread write it after every queued step) and waits for it; after a failed
// write nothing more is written, so the file stays readable up to its last good step.
impl Drop for Recorder {
    fn drop(&mut self) {
        self.close();
    }
}

/// The world node's sink: a recorder's error goes to the world node as its source.
impl StepSink for Recorder {
    fn restarted(&mut self, port: &mut dyn WorldPort) -> Result<(), murmur_runtime::Error> {
        port.want_dists()
    }

    fn frame(
        &mut self,
        header: &FrameHeader,
        view: &StateView,
    ) -> Result<(), murmur_runtime::Error> {
        Recorder::frame(self, header, view);
        Ok(())
    }

    fn command(&mut self, cmd: &Command, received_ns: u64) {
        Recorder::command(self, cmd, received_ns);
    }

    fn end_step(&mut self, port: &mut dyn WorldPort) -> Result<(), murmur_runtime::Error> {
        if !self.has_frame {
            return Ok(());
        }
        let h = self.header();
        if self.mode_lockstep {
            // Every robot still alive at the frame; one that failed during the step may still
            // have published (its neighbours may read it next step).
            let layout = FrameLayout::new(h.n_robots as usize, h.n_flocks as usize);
            let alive: Vec<u32> = {
                let view = layout.view(&self.cur.frame[HEADER_WORDS..])?;
                (0..h.n_robots)
                    .filter(|&i| view.status[i as usize] & STATUS_FAILED == 0)
                    .collect()
            };
            for i in alive {
                if let Some(d) = port.read_dist(i, Some(h.step))? {
                    let now = monotonic_ns();
                    self.cur.dists.push((d, now));
                }
            }
        } else {
            // Real time: the newest distribution of each robot that sent a command this tick.
            let robots: Vec<u32> = self.cur.commands.iter().map(|(c, _)| c.robot).collect();
            for i in robots {
                if self.cur.dists.iter().any(|(d, _)| d.robot == i) {
                    continue;
                }
                if let Some(d) = port.read_dist(i, None)? {
                    let now = monotonic_ns();
                    self.cur.dists.push((d, now));
                }
            }
        }
        Recorder::end_step(self).map_err(murmur_runtime::Error::sink)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::Ending;
    use crate::testutil::*;
    use murmur_world::Vec2;

    /// `m` without the clock offset its recorder gave it.
    fn unclocked(m: &Meta) -> Meta {
        assert!(m.clock_offset_ns.is_some());
        Meta {
            clock_offset_ns: None,
            ..m.clone()
        }
    }

    #[test]
    fn a_recording_round_trips_and_the_mcap_crate_reads_it() {
        let out = Shared::new(usize::MAX);
        let (rec, _, want) = record(out.clone(), 4);
        assert_eq!(rec.finish().unwrap(), 4);
        let bytes = out.get();
        let (r, steps) = read(&bytes).unwrap();
        assert_eq!(&unclocked(r.meta()), &meta());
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

        let e = Recorder::create(Path::new("/dev/full"), &meta(), None)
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
        assert_eq!(&unclocked(r.meta()), &meta());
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

    #[test]
    fn view_channels_ride_in_each_step_chunk_and_decode_to_the_frames() {
        use crate::view::{self, ViewScene};
        use foxglove::messages::{FrameTransforms, PosesInFrame, SceneUpdate};
        use prost::Message;
        let out = Shared::new(usize::MAX);
        let w0 = world();
        let view = ViewScene::from_world(&w0);
        let rec = Recorder::with_options(
            "view.mcap",
            Box::new(out.clone()),
            &meta(),
            true,
            Some(view),
        );
        let mut rec = rec.unwrap();
        let mut w = world();
        let mut frames = Vec::new();
        for k in 0..3 {
            let h = murmur_runtime::world_node::header(&w, k, 0xabcd, false);
            rec.frame(&h, &w.view());
            frames.push(w.positions().to_vec());
            rec.end_step().unwrap();
            w.step(&[Vec2::new(0.2, 0.0); 3]);
        }
        rec.finish().unwrap();
        let bytes = out.get();
        // murmur's reader reads past them, to the same steps.
        let (r, steps) = read(&bytes).unwrap();
        assert_eq!(steps.len(), 3);
        let offset = r.meta().clock_offset_ns.unwrap();
        // One chunk per step still (and the metadata's).
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.chunk_indexes.len(), 4);
        let mut scenes = Vec::new();
        let (mut poses, mut tfs, mut obstacles) = (0, 0, 0);
        let mut frame_times = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let topic = m.channel.topic.as_str();
            if topic == TOPIC_FRAME {
                frame_times.push(m.log_time);
                continue;
            }
            if !topic.starts_with("/murmur/view/") {
                continue;
            }
            let schema = m.channel.schema.as_ref().unwrap();
            assert_eq!(m.channel.message_encoding, "protobuf");
            assert_eq!(schema.encoding, "protobuf");
            // Log times are wall clock: the frame's stamp plus the offset.
            assert!(m.log_time > 1_600_000_000_000_000_000, "{}", m.log_time);
            assert_eq!(Some(&m.log_time), frame_times.last());
            match topic {
                view::TOPIC_SCENE => {
                    assert_eq!(schema.name, "foxglove.SceneUpdate");
                    scenes.push(SceneUpdate::decode(&m.data[..]).unwrap());
                }
                view::TOPIC_OBSTACLES => {
                    let o = SceneUpdate::decode(&m.data[..]).unwrap();
                    let n = o.entities.iter().filter(|e| e.id.starts_with("obstacle/"));
                    assert_eq!(n.count(), w0.scene().obstacles.len());
                    obstacles += 1;
                }
                view::TOPIC_TF => {
                    let t = FrameTransforms::decode(&m.data[..]).unwrap();
                    assert_eq!(t.transforms[0].parent_frame_id, view::FRAME);
                    tfs += 1;
                }
                t if t == view::topic_poses(0) => {
                    assert_eq!(schema.name, "foxglove.PosesInFrame");
                    let p = PosesInFrame::decode(&m.data[..]).unwrap();
                    assert_eq!(p.poses.len(), 3);
                    poses += 1;
                }
                t => panic!("unexpected view topic {t}"),
            }
        }
        assert_eq!((poses, tfs, obstacles), (3, 3, 1));
        assert_eq!(scenes.len(), 3);
        for (k, (scene, s)) in scenes.iter().zip(&steps).enumerate() {
            assert_eq!(frame_times[k], s.header.stamp_ns + offset);
            let robots: Vec<_> = scene
                .entities
                .iter()
                .filter(|e| e.id.starts_with("robot/"))
                .collect();
            assert_eq!(robots.len(), 3);
            for (i, e) in robots.iter().enumerate() {
                let p = e.cylinders[0].pose.unwrap().position.unwrap();
                let want = s.view().p[i];
                assert_eq!((p.x, p.y), (want.x as f64, want.y as f64));
                assert_eq!(want, frames[k][i]);
                // The message's own stamp is the frame's CLOCK_MONOTONIC stamp.
                assert_eq!(e.timestamp.unwrap().total_nanos(), s.header.stamp_ns);
            }
        }
    }
}
