//! Reading a recording ([`RecordingReader`]): linearly, record by record, checking each
//! chunk's CRC, so that a file whose writer was killed reads up to its last complete step and
//! says how it ends ([`Ending`]). Also [`open`]: a recording with the scenario it embeds,
//! checked against its fingerprint, and [`About`], a recording's description.

use crate::error::{last_good, RecordError};
use crate::format::*;
use mcap::records::{op, MessageHeader, Record};
use murmur_runtime::fingerprint::config_hash;
use murmur_runtime::kind;
use murmur_runtime::msg::{Command, DistMsg, FrameHeader, FrameLayout};
use murmur_world::{Scenario, StateView};
use serde::Serialize;
use std::collections::HashMap;
use std::fmt;
use std::io::Read;
use std::path::Path;

/// A message as recorded, with its MCAP times.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stamped<T> {
    pub msg: T,
    /// When the world took (command) or read (distribution) it (CLOCK_MONOTONIC ns).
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
    /// recording, another format version) name the file.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let name = path.display().to_string();
        // Before opening: opening a FIFO blocks until someone writes to it.
        if std::fs::metadata(path).is_ok_and(|m| !m.is_file()) {
            return Err(RecordError::NotAFile {
                path: path.to_path_buf(),
            });
        }
        let file = std::fs::File::open(path).map_err(|source| RecordError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        let len = file
            .metadata()
            .map_err(|source| RecordError::Io {
                name: name.clone(),
                what: "cannot read its size",
                at: None,
                source,
            })?
            .len();
        Self::from_reader(&name, Box::new(std::io::BufReader::new(file)), len)
    }

    /// Read from any input of `len` bytes; `name` is what messages call it.
    pub fn from_reader(name: &str, input: Box<dyn Read>, len: u64) -> Result<Self, RecordError> {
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
        let name = || name.to_string();
        let mut magic = [0u8; 8];
        if len < 8 || r.input.read_exact(&mut magic).is_err() || magic != mcap::MAGIC {
            return Err(RecordError::NotMcap { name: name() });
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
                            return Err(RecordError::FrameBeforeMeta { name: name() })
                        }
                        Ok(_) => {}
                        Err(what) => return Err(RecordError::Invalid { name: name(), what }),
                    }
                }
                Err(Stop::Eof) | Err(Stop::Truncated) => {
                    return Err(RecordError::NoMeta { name: name() })
                }
            }
        }
        let meta = *meta.expect("loop ends with it");
        if meta.format != FORMAT {
            return Err(RecordError::Format {
                name: name(),
                format: meta.format,
            });
        }
        if meta.format_version != FORMAT_VERSION {
            return Err(RecordError::FormatVersion {
                name: name(),
                version: meta.format_version,
                murmur_version: meta.murmur_version,
            });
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
        let good = last_good(self.last_step, self.steps);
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
                let offset = self.meta.clock_offset_ns.unwrap_or(0);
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
                    Some(Topic::Command) => step.commands.push(stamped(
                        decode_pod::<Command>(&data, "command")?,
                        &header,
                        offset,
                    )),
                    Some(Topic::Dist) => step.dists.push(stamped(
                        decode_pod::<DistMsg>(&data, "distribution")?,
                        &header,
                        offset,
                    )),
                    Some(Topic::Other) => {}
                }
            }
            _ => {}
        }
        Ok(None)
    }
}

/// `msg` with its CLOCK_MONOTONIC times: the log times less the recording's clock offset.
fn stamped<T>(msg: T, h: &MessageHeader, offset: u64) -> Stamped<T> {
    Stamped {
        msg,
        log_time: h.log_time.saturating_sub(offset),
        publish_time: h.publish_time.saturating_sub(offset),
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

/// Open a recording and take the scenario it embeds, checked against its fingerprint (the
/// config hash of the scenario, seed and policy) and its robot count.
pub fn open(file: &Path) -> Result<(RecordingReader, Scenario), RecordError> {
    let reader = RecordingReader::open(file)?;
    let name = || reader.name().to_string();
    let m = reader.meta();
    let Some(mut scenario) = m.resolved.clone() else {
        return Err(RecordError::NoScenario { name: name() });
    };
    scenario.source_name = format!("recording {}", reader.name());
    let hash = config_hash(&scenario, m.scenario.seed, &m.scenario.policy);
    if hash != m.config_hash {
        return Err(RecordError::Fingerprint {
            name: name(),
            seed: m.scenario.seed,
            policy: m.scenario.policy.clone(),
            hash,
            recorded: m.config_hash,
        });
    }
    if scenario.robots() != m.robots {
        return Err(RecordError::Robots {
            name: name(),
            recorded: m.robots,
            scenario: scenario.robots(),
        });
    }
    Ok((reader, scenario))
}

/// A recording's description and how it ends, shared by replay's reports.
#[derive(Serialize, Debug)]
pub struct About {
    pub file: String,
    pub mode: RunMode,
    pub transport: Transport,
    pub robots: usize,
    pub scenario: String,
    pub seed: u64,
    pub policy: String,
    pub planned_steps: u64,
    /// complete, unfinished, truncated or corrupt.
    pub ending: String,
    /// Steps read (complete ones).
    pub steps: u64,
    pub last_step: Option<u64>,
    pub ending_message: String,
    #[serde(skip)]
    pub ending_summary: String,
    #[serde(skip)]
    pub ended: Option<Ending>,
}

impl About {
    /// The description of `r`, as far as it has been read.
    pub fn of(r: &RecordingReader) -> About {
        let m = r.meta();
        About {
            file: r.name().to_string(),
            mode: m.mode,
            transport: m.transport,
            robots: m.robots,
            scenario: m.scenario.scenario.clone(),
            seed: m.scenario.seed,
            policy: m.scenario.policy.clone(),
            planned_steps: m.planned_steps,
            ending: r.ending().map_or("unread".into(), |e| e.to_string()),
            steps: r.steps(),
            last_step: r.last_step(),
            ending_message: r.ending_message(),
            ending_summary: r.ending_summary(),
            ended: r.ending().cloned(),
        }
    }

    /// A corrupt recording is an error; one cut short a warning (`Some`).
    pub fn verdict(&self) -> Result<Option<String>, RecordError> {
        match &self.ended {
            Some(Ending::Complete) => Ok(None),
            Some(Ending::Corrupt { at, what }) => Err(RecordError::Corrupt {
                name: self.file.clone(),
                at: *at,
                what: what.clone(),
                last_step: self.last_step,
                steps: self.steps,
            }),
            _ => Ok(Some(self.ending_message.clone())),
        }
    }

    /// "in-process run", "lockstep over uds", ...
    pub fn how(&self) -> String {
        kind::how(self.mode, self.transport)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::*;
    use crate::writer::Recorder;
    use std::collections::BTreeMap;
    use std::io::Cursor;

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
    fn bad_input_is_one_line_naming_the_file() {
        let e = RecordingReader::open(Path::new("/nonexistent/x.mcap"))
            .err()
            .unwrap()
            .one_line();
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
