//! What the crate's tests share: an output that can fill up, a small world, a recording of
//! a few steps and the steps it should read back as.

use crate::error::RecordError;
use crate::format::*;
use crate::reader::{RecordingReader, Stamped, Step};
use crate::writer::Recorder;
use murmur_runtime::msg::{Command, DistMsg, FrameHeader, FrameLayout, MSG_VERSION};
use murmur_world::{Overrides, Scenario, Vec2, World};
use std::io::{Cursor, Write};
use std::sync::{Arc, Mutex};

/// An output the test can read back; fails with "disk full" after `limit` bytes.
#[derive(Clone)]
pub(crate) struct Shared {
    bytes: Arc<Mutex<Vec<u8>>>,
    limit: usize,
}

impl Shared {
    pub(crate) fn new(limit: usize) -> Self {
        Shared {
            bytes: Arc::default(),
            limit,
        }
    }
    pub(crate) fn get(&self) -> Vec<u8> {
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

pub(crate) fn world() -> World {
    let mut s = Scenario::load("paper-grid").unwrap();
    s.apply(&Overrides {
        robots: Some(3),
        obstacles: Some(2),
        steps: Some(10),
    })
    .unwrap();
    s.build(5).unwrap()
}

pub(crate) fn meta() -> Meta {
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

pub(crate) fn command(i: u32, k: u64) -> Command {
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

pub(crate) fn dist(i: u32, k: u64) -> DistMsg {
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
pub(crate) fn record(out: Shared, steps: u64) -> (Recorder, Vec<u64>, Vec<Step>) {
    record_with(Recorder::with_output, out, steps)
}

/// A recorder's constructor ([`Recorder::with_output`], [`Recorder::with_writer_thread`]).
pub(crate) type Make = fn(&str, Box<dyn Write + Send>, &Meta) -> Result<Recorder, RecordError>;

/// [`record`] with the recorder `make` makes (the offsets are only right without a thread).
pub(crate) fn record_with(make: Make, out: Shared, steps: u64) -> (Recorder, Vec<u64>, Vec<Step>) {
    let mut w = world();
    let mut rec = make("test.mcap", Box::new(out), &meta()).unwrap();
    let mut ends = vec![rec.bytes_written()];
    let mut want = Vec::new();
    for k in 0..steps {
        let h = murmur_runtime::world_node::header(&w, k, 0xabcd, false);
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

pub(crate) fn read(bytes: &[u8]) -> Result<(RecordingReader, Vec<Step>), String> {
    let mut r = RecordingReader::from_reader(
        "test.mcap",
        Box::new(Cursor::new(bytes.to_vec())),
        bytes.len() as u64,
    )
    .map_err(|e| e.one_line())?;
    let mut steps = Vec::new();
    while let Some(s) = r.next_step() {
        steps.push(s);
    }
    Ok((r, steps))
}
