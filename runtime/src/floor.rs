//! The latency floor: a bare fan-out/fan-in over a transport with the same processes, the
//! same frame size and the same wake-ups as a lock-step run, and no simulation or policy work.
//! The world sends a frame and waits for every agent's reply; the agents reply at once.

use crate::clock::monotonic_ns;
use crate::latency::Stage;
use crate::msg::{Command, FrameHeader, MSG_VERSION};
use crate::transport::{AgentPort, WorldPort};
use crate::world_node::{hello, wait_for_agents};
use std::time::Duration;

/// Send `warmup + rounds` frames of `words` words to `n` agents and time each full round
/// trip after the first `warmup`. Also returns the wall time of all rounds.
pub fn floor_world(
    port: &mut dyn WorldPort,
    n: usize,
    words: usize,
    rounds: u64,
    warmup: u64,
    timeout: Duration,
) -> Result<(Stage, Duration), crate::Error> {
    wait_for_agents(port, n, timeout, &crate::Cancel::new())?;
    let start = std::time::Instant::now();
    let mut stage = Stage::default();
    let mut header = FrameHeader {
        version: MSG_VERSION,
        n_robots: n as u32,
        ..Default::default()
    };
    let mut got = vec![false; n];
    let result = (|| {
        for step in 0..warmup + rounds {
            header.step = step;
            let mut stamp = 0;
            port.publish_frame(&header, words, &mut |w| {
                // Touch every word, as a real frame write does.
                for (k, x) in w.iter_mut().enumerate() {
                    *x = k as u32 ^ step as u32;
                }
            })?;
            got.iter_mut().for_each(|g| *g = false);
            let mut count = 0;
            let deadline = std::time::Instant::now() + timeout;
            while count < n {
                while let Some(c) = port.try_recv_command()? {
                    let i = c.robot as usize;
                    if c.step == step && i < n && !got[i] {
                        got[i] = true;
                        count += 1;
                        stamp = c.frame_stamp_ns;
                    }
                }
                if count < n {
                    let now = std::time::Instant::now();
                    if now >= deadline {
                        return Err(crate::Error::Timeout(format!(
                            "floor: round {step} timed out"
                        )));
                    }
                    port.wait_command(n - count, deadline - now)?;
                }
            }
            if step >= warmup {
                stage.record_span(stamp, monotonic_ns());
            }
        }
        Ok(())
    })();
    header.shutdown = 1;
    let _ = port.publish_frame(&header, words, &mut |w| w.fill(0));
    result.map(|()| (stage, start.elapsed()))
}

/// Reply to every frame at once until the world says stop.
pub fn floor_agent(
    port: &mut dyn AgentPort,
    id: u32,
    timeout: Duration,
) -> Result<(), crate::Error> {
    let hello = hello(id);
    let mut first = true;
    let mut waited = Duration::ZERO;
    loop {
        if first {
            port.send_command(&hello)?;
        }
        let t = if first {
            Duration::from_millis(50)
        } else {
            timeout
        };
        let mut reply = None;
        let got = port.recv_frame(t, &mut |h, w| {
            let now = monotonic_ns();
            // Read the payload, as an agent building its view would.
            let checksum = w.iter().fold(0u32, |a, &x| a.wrapping_add(x));
            std::hint::black_box(checksum);
            reply = Some((
                h.shutdown != 0,
                Command {
                    version: MSG_VERSION,
                    robot: id,
                    step: h.step,
                    frame_stamp_ns: h.stamp_ns,
                    recv_ns: now,
                    decided_ns: now,
                    ..Default::default()
                },
            ));
        })?;
        if !got {
            if first && waited < timeout {
                waited += t;
                continue;
            }
            return Err(crate::error::failed!(
                "floor agent {id}: no frame for {:.1} s",
                timeout.as_secs_f64()
            ));
        }
        first = false;
        match reply {
            Some((true, _)) => return Ok(()),
            Some((false, c)) => port.send_command(&c)?,
            None => {}
        }
    }
}
