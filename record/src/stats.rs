//! Replay's summary of a recording ([`stats`]): latency percentiles per stage from the
//! recorded command stamps; steps, commands, duration, size.

use crate::error::RecordError;
use crate::format::RunMode;
use crate::reader::{About, RecordingReader};
use murmur_runtime::latency::{LatencyReport, StepLatency};
use serde::Serialize;
use std::path::Path;

#[derive(Serialize, Debug)]
pub struct StatsReport {
    #[serde(flatten)]
    pub about: About,
    pub commands: u64,
    pub distributions: u64,
    /// Simulated time of the last frame (s).
    pub sim_time_s: f64,
    /// First frame sent → last command taken (s); none without transport stamps.
    pub wall_s: Option<f64>,
    pub file_bytes: u64,
    pub bytes_per_step: f64,
    /// Per stage, from the recorded command stamps (every step, no warm-up left out).
    pub latency_us: Option<LatencyReport>,
    pub note: Option<String>,
}

/// Latency percentiles per stage from the recorded stamps; steps, robots, duration.
pub fn stats(file: &Path) -> Result<StatsReport, RecordError> {
    let mut reader = RecordingReader::open(file)?;
    let name = reader.name().to_string();
    let mode = reader.meta().mode;
    let mut lat = StepLatency::default();
    let (mut commands, mut dists, mut stamped) = (0u64, 0u64, 0u64);
    let (mut sim_time, mut first_ns, mut last_ns) = (0.0, None, 0u64);
    while let Some(s) = reader.next_step() {
        commands += s.commands.len() as u64;
        dists += s.dists.len() as u64;
        sim_time = s.header.sim_time;
        let mut last_in = None;
        for c in &s.commands {
            let m = &c.msg;
            if m.recv_ns == 0 || m.sent_ns == 0 {
                continue; // in-process: no transport
            }
            stamped += 1;
            lat.to_agent.record_span(m.frame_stamp_ns, m.recv_ns);
            lat.decide.record_span(m.recv_ns, m.decided_ns);
            lat.to_world.record_span(m.sent_ns, c.log_time);
            last_in = Some(last_in.map_or(c.log_time, |t: u64| t.max(c.log_time)));
        }
        if let Some(t) = last_in {
            first_ns.get_or_insert(s.header.stamp_ns);
            last_ns = last_ns.max(t);
            if mode == RunMode::Lockstep {
                lat.step.record_span(s.header.stamp_ns, t);
            }
        }
    }
    let file_bytes = std::fs::metadata(file)
        .map_err(|source| RecordError::Io {
            name,
            what: "cannot read its size",
            at: None,
            source,
        })?
        .len();
    let steps = reader.steps();
    let note = match mode {
        _ if stamped > 0 && mode == RunMode::Realtime => Some(
            "real time: agents decide on their own clocks from the newest frame (`to_agent` is that frame's age), \
             so there is no lock-step round trip (`step` is empty)"
                .to_string(),
        ),
        _ if stamped > 0 => None,
        RunMode::Run => Some(
            "in-process run: no transport, so no stamps to time (`murmur run` reports its decision time)"
                .to_string(),
        ),
        _ => Some("no command carries transport stamps".to_string()),
    };
    let report = StatsReport {
        about: About::of(&reader),
        commands,
        distributions: dists,
        sim_time_s: sim_time,
        wall_s: first_ns.map(|f| last_ns.saturating_sub(f) as f64 / 1e9),
        file_bytes,
        bytes_per_step: if steps > 0 {
            file_bytes as f64 / steps as f64
        } else {
            0.0
        },
        latency_us: (stamped > 0).then(|| lat.report()),
        note,
    };
    Ok(report)
}

impl StatsReport {
    /// A corrupt recording is an error; one cut short a warning (`Some`).
    pub fn verdict(&self) -> Result<Option<String>, RecordError> {
        self.about.verdict()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{record, Shared};

    #[test]
    fn stats_count_what_was_recorded_and_time_the_stamped_commands() {
        let out = Shared::new(usize::MAX);
        record(out.clone(), 4).0.finish().unwrap();
        let path = tempfile::Builder::new()
            .suffix(".mcap")
            .tempfile()
            .unwrap()
            .into_temp_path();
        std::fs::write(&path, out.get()).unwrap();
        let r = stats(&path).unwrap();
        // Robot 2 sends nothing at step 2.
        assert_eq!((r.about.steps, r.commands, r.distributions), (4, 11, 11));
        assert_eq!(r.file_bytes, out.get().len() as u64);
        let l = r.latency_us.expect("stamped commands");
        assert_eq!((l.decide.count, l.step.count), (11, 4));
        assert_eq!(r.note, None);
        assert_eq!(r.verdict().unwrap(), None);
    }
}
