//! Replay's check of a recording ([`verify`]): every robot's observation is rebuilt from the
//! recorded frame exactly as an agent builds it (the frame's words viewed with `FrameLayout`,
//! neighbours within d_in, the same `Observation::build`), its decision re-run (the
//! recording's policy, one `murmur_policies::Decider` per robot, seeded as the run was) with
//! the *recorded* distributions of its neighbours at the previous step (none at step 0, or for
//! a neighbour with none recorded), and the recorded acceleration and distribution must be the
//! same bits. A recording embeds the scenario its run was built from (`Meta::resolved`), so it
//! replays anywhere, even after the scenario file changed or from another directory.

use crate::error::RecordError;
use crate::format::RunMode;
use crate::reader::{open, About};
use murmur_policies::Decider;
use murmur_world::action::ActionDist;
use murmur_world::observation::{neighbors_into, others_into, others_range, STATUS_FAILED};
use murmur_world::{FaultySensing, Observation};
use serde::Serialize;
use std::path::Path;

/// A robot left out of the check from some step on.
#[derive(Serialize, Debug, Clone)]
pub struct Skipped {
    pub robot: u32,
    pub step: u64,
    pub reason: &'static str,
}

#[derive(Serialize, Debug, Clone)]
pub struct Mismatch {
    pub robot: u32,
    pub step: u64,
    pub what: String,
}

#[derive(Serialize, Debug)]
pub struct VerifyReport {
    #[serde(flatten)]
    pub about: About,
    pub steps_checked: u64,
    pub decisions_checked: u64,
    pub mismatches: u64,
    pub first_mismatch: Option<Mismatch>,
    pub skipped: Vec<Skipped>,
    pub ok: bool,
}

fn bits(v: &[f32]) -> impl Iterator<Item = u32> + '_ {
    v.iter().map(|x| x.to_bits())
}

/// Re-run every decision of the recording `file` (see the module's documentation).
pub fn verify(file: &Path) -> Result<VerifyReport, RecordError> {
    let (mut reader, scenario) = open(file)?;
    let (seed, policy) = (
        reader.meta().scenario.seed,
        reader.meta().scenario.policy.clone(),
    );
    let name = reader.name().to_string();
    let meta = reader.meta().clone();
    if meta.mode == RunMode::Realtime {
        return Err(RecordError::Realtime { name });
    }
    let params = scenario.params;
    let n = meta.robots;
    // The run's seeded faults, re-created as the agents applied them; and each robot's last
    // decision (a lost cycle repeats it).
    let mut sensing: Option<Vec<FaultySensing>> = scenario.faults.any().then(|| {
        (0..n as u32)
            .map(|i| {
                FaultySensing::new(
                    &scenario.faults,
                    seed,
                    i,
                    params.physics.dt,
                    params.open.d_o_max,
                )
            })
            .collect()
    });
    let mut deciders: Vec<Decider> = (0..n as u32)
        .map(|i| Decider::new(&policy, &params, seed, i))
        .collect::<Result<_, _>>()
        .map_err(|source| RecordError::Policy {
            name: name.clone(),
            policy: policy.clone(),
            source,
        })?;
    // The distributions recorded at the previous step, by robot.
    let mut prev: Vec<Option<ActionDist>> = vec![None; n];
    let mut next: Vec<Option<ActionDist>> = vec![None; n];
    let mut skipped_from: Vec<Option<u64>> = vec![None; n];
    let mut skipped = Vec::new();
    let mut obs = Observation::default();
    let (mut nbrs, mut others) = (Vec::new(), Vec::new());
    let (mut steps_checked, mut decisions, mut mismatches) = (0u64, 0u64, 0u64);
    let mut first: Option<Mismatch> = None;
    let mut expect_step = 0u64;
    while let Some(s) = reader.next_step() {
        let k = s.header.step;
        if k != expect_step {
            return Err(RecordError::StepOrder {
                name,
                step: k,
                previous: expect_step.wrapping_sub(1),
            });
        }
        expect_step += 1;
        if s.header.n_robots as usize != n || s.header.config_hash != meta.config_hash {
            return Err(RecordError::ForeignFrame {
                name,
                step: k,
                robots: s.header.n_robots,
                config_hash: s.header.config_hash,
            });
        }
        let view = s.view();
        let mut cmd = vec![None; n];
        for c in &s.commands {
            cmd[c.msg.robot as usize] = Some(c.msg);
        }
        next.iter_mut().for_each(|d| *d = None);
        for d in &s.dists {
            next[d.msg.robot as usize] = Some(d.msg.probs);
        }
        for i in 0..n {
            if skipped_from[i].is_some() {
                continue;
            }
            let reason = if view.status[i] & STATUS_FAILED != 0 {
                Some("marked failed")
            } else if cmd[i].is_none() {
                Some("no command")
            } else {
                None
            };
            if let Some(reason) = reason {
                skipped_from[i] = Some(k);
                skipped.push(Skipped {
                    robot: i as u32,
                    step: k,
                    reason,
                });
                continue;
            }
            let c = cmd[i].expect("checked");
            neighbors_into(&view, None, i, params.open.d_in, &mut nbrs);
            others_into(&view, i, others_range(&params), &mut others);
            obs.build(&view, i, &nbrs, &others);
            let lost = match sensing.as_mut().map(|f| f[i].next(&obs)) {
                Some(Some(seen)) => {
                    obs.clone_from(seen);
                    false
                }
                Some(None) => true,
                None => false,
            };
            // The recorded distributions of the previous step (none at step 0, none of a
            // robot without one recorded: the decider's rule).
            let d = if lost {
                deciders[i].hold().clone()
            } else {
                deciders[i].decide(&obs, |j| prev[j as usize])
            };
            decisions += 1;
            let a: [f32; 2] = d.accel.into();
            let what = if !bits(&a).eq(bits(&c.accel)) {
                Some(format!(
                    "acceleration recorded ({}, {}), re-run ({}, {})",
                    c.accel[0], c.accel[1], a[0], a[1]
                ))
            } else {
                match &next[i] {
                    None => Some("no distribution recorded".to_string()),
                    Some(p) if !bits(p).eq(bits(&d.dist)) => {
                        let at = (0..p.len())
                            .find(|&j| p[j].to_bits() != d.dist[j].to_bits())
                            .expect("differs");
                        Some(format!(
                            "distribution differs at action {at}: recorded {}, re-run {}",
                            p[at], d.dist[at]
                        ))
                    }
                    Some(_) => None,
                }
            };
            if let Some(what) = what {
                mismatches += 1;
                first.get_or_insert(Mismatch {
                    robot: i as u32,
                    step: k,
                    what,
                });
            }
        }
        std::mem::swap(&mut prev, &mut next);
        steps_checked += 1;
    }
    let report = VerifyReport {
        about: About::of(&reader),
        steps_checked,
        decisions_checked: decisions,
        mismatches,
        first_mismatch: first,
        skipped,
        ok: mismatches == 0,
    };
    Ok(report)
}

impl VerifyReport {
    /// The verdict: an error if a decision differs, the file is corrupt or no step could be
    /// checked; `Ok(Some(warning))` if the recording was cut short.
    pub fn verdict(&self) -> Result<Option<String>, RecordError> {
        if let Some(m) = &self.first_mismatch {
            return Err(RecordError::Mismatch {
                name: self.about.file.clone(),
                count: self.mismatches,
                robot: m.robot,
                step: m.step,
                what: m.what.clone(),
            });
        }
        let warning = self.about.verdict()?;
        if self.steps_checked == 0 {
            return Err(RecordError::NothingToCheck {
                name: self.about.file.clone(),
            });
        }
        Ok(warning)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::{Meta, ScenarioMeta, Transport};
    use crate::testutil::{record, Shared};
    use crate::writer::Recorder;
    use murmur_policies::Rollout;
    use murmur_runtime::fingerprint::config_hash;
    use murmur_runtime::msg::{Command, DistMsg, MSG_VERSION};
    use murmur_runtime::world_node::header;
    use murmur_world::{Overrides, Scenario, World};

    /// `name` in a fresh directory, removed with it when the directory is dropped (also
    /// when the test fails).
    fn temp(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        (dir, path)
    }

    const SEED: u64 = 3;

    /// Paper-grid with `robots`, `obstacles` and `steps` at seed [`SEED`], its world, and
    /// the metadata of its in-process recording: naming `policy`, fingerprinted as if the
    /// run's policy were `hashed` (the same for an honest recording).
    fn run_meta(
        robots: usize,
        obstacles: usize,
        steps: u64,
        policy: &str,
        hashed: &str,
    ) -> (Scenario, World, Meta) {
        let mut s = Scenario::load("paper-grid").unwrap();
        s.apply(&Overrides {
            robots: Some(robots),
            obstacles: Some(obstacles),
            steps: Some(steps),
        })
        .unwrap();
        s.resolve(SEED).unwrap();
        let world = s.build(SEED).unwrap();
        let meta = Meta::new(
            "test",
            RunMode::Run,
            Transport::InProcess,
            config_hash(&s, SEED, hashed),
            world.len(),
            world.num_flocks(),
            s.steps,
            ScenarioMeta {
                scenario: "paper-grid".into(),
                seed: SEED,
                policy: policy.into(),
                ..Default::default()
            },
            Some(s.clone()),
        );
        (s, world, meta)
    }

    /// An in-process run of 4 robots for 12 steps, recorded as `murmur run` records it, with
    /// robot 1's acceleration at step 5 nudged by one bit if `tamper`.
    fn recorded_run(path: &Path, tamper: bool) {
        let (seed, policy) = (SEED, "olfati-saber");
        let (s, world, meta) = run_meta(4, 3, 12, policy, policy);
        let hash = meta.config_hash;
        // With the view channels: verify reads past them.
        let view = crate::ViewScene::from_world(&world);
        let mut rollout = Rollout::with_faults(world, policy, seed, &s.faults).unwrap();
        let mut rec = Recorder::create(path, &meta, Some(view)).unwrap();
        for _ in 0..s.steps {
            let w = rollout.world();
            rec.frame(&header(w, w.step_index(), hash, false), &w.view());
            rollout.step();
            let step = rollout.world().step_index() - 1;
            let decided = rollout.accelerations().iter().zip(rollout.distributions());
            for (i, (a, d)) in decided.enumerate() {
                let mut accel: [f32; 2] = (*a).into();
                if tamper && step == 5 && i == 1 {
                    accel[0] = f32::from_bits(accel[0].to_bits() ^ 1);
                }
                let (robot, version) = (i as u32, MSG_VERSION);
                let cmd = Command {
                    version,
                    robot,
                    step,
                    accel,
                    ..Default::default()
                };
                rec.command(&cmd, 0);
                let probs = d.expect("no robot fails");
                let dist = DistMsg {
                    version,
                    robot,
                    step,
                    stamp_ns: 0,
                    probs,
                };
                rec.dist(&dist, 0);
            }
            rec.end_step().unwrap();
        }
        rec.finish().unwrap();
    }

    #[test]
    fn a_recorded_run_verifies_and_a_changed_decision_does_not() {
        let (_good, good) = temp("verify-good.mcap");
        recorded_run(&good, false);
        let r = verify(&good).unwrap();
        assert!(r.ok, "{r:?}");
        assert_eq!((r.steps_checked, r.decisions_checked), (12, 48));
        assert_eq!(r.verdict().unwrap(), None);

        let (_bad, bad) = temp("verify-bad.mcap");
        recorded_run(&bad, true);
        let r = verify(&bad).unwrap();
        let m = r.first_mismatch.as_ref().expect("a mismatch");
        assert_eq!((m.robot, m.step, r.mismatches), (1, 5, 1), "{r:?}");
        let e = r.verdict().unwrap_err();
        assert!(matches!(
            e,
            RecordError::Mismatch {
                robot: 1,
                step: 5,
                ..
            }
        ));
        assert!(
            e.to_string().contains("robot 1 at step 5: acceleration"),
            "{e}"
        );
    }

    /// A recording of one step whose metadata names `policy`, fingerprinted as if the run's
    /// policy were `hashed`.
    fn forged(path: &Path, policy: &str, hashed: &str) {
        let (_, world, meta) = run_meta(3, 2, 1, policy, hashed);
        let hash = meta.config_hash;
        let mut rec = Recorder::create(path, &meta, None).unwrap();
        rec.frame(&header(&world, 0, hash, false), &world.view());
        rec.end_step().unwrap();
        rec.finish().unwrap();
    }

    #[test]
    fn a_forged_policy_is_named_as_forged_metadata_and_never_read_as_a_file() {
        let (_forged, path) = temp("verify-forged.mcap");
        // Edited after writing: the fingerprint says so, naming what the metadata claims.
        forged(&path, "/etc/passwd", "olfati-saber");
        let e = verify(&path).unwrap_err();
        assert!(matches!(e, RecordError::Fingerprint { .. }), "{e}");
        let text = e.to_string();
        assert!(
            text.contains("policy `/etc/passwd`") && text.contains("changed after it was written"),
            "{text}"
        );
        // Forged with a matching fingerprint: a path that is no weights file is refused
        // by name, its contents never echoed; a huge name is cut short.
        forged(&path, "/etc/passwd", "/etc/passwd");
        let text = murmur_policies::one_line(&verify(&path).unwrap_err());
        assert!(text.contains("unknown policy"), "{text}");
        assert!(!text.contains("root:"), "{text}");
        let long = "x".repeat(100_000);
        forged(&path, &long, "olfati-saber");
        let text = murmur_policies::one_line(&verify(&path).unwrap_err());
        assert!(text.len() < 600, "{} bytes", text.len());
        // A huge name with a matching fingerprint: the policy's own error is cut short too.
        forged(&path, &long, &long);
        let text = murmur_policies::one_line(&verify(&path).unwrap_err());
        assert!(text.contains("unknown policy"), "{text}");
        assert!(text.len() < 1000, "{} bytes", text.len());
    }

    #[test]
    fn a_recording_that_is_not_a_regular_file_is_refused_without_blocking() {
        let (_fifo, fifo) = temp("verify-fifo.mcap");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: plain mkfifo(3) on a path this test owns.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = verify(&fifo).unwrap_err();
        assert!(matches!(e, RecordError::NotAFile { .. }), "{e}");
    }

    #[test]
    fn a_recording_without_its_scenario_is_refused() {
        let out = Shared::new(usize::MAX);
        record(out.clone(), 2).0.finish().unwrap();
        let (_none, path) = temp("verify-none.mcap");
        std::fs::write(&path, out.get()).unwrap();
        let e = verify(&path).unwrap_err();
        assert!(matches!(e, RecordError::NoScenario { .. }), "{e}");
    }
}
