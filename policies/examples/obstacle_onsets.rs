//! What a robot saw and chose in the steps before each of its obstacle contact onsets: its
//! speed, its nearest LiDAR reading and the speed it closes on it at, the probability of the
//! action it took (a greedy policy's largest), and whether the shield's braking check
//! ([`SafetyCheck`] at the run-time clearance) held that action safe. Ends with a summary:
//! how many steps before the onset the check first flagged the action taken, and the mean
//! largest probability before onsets against the episode's over all robots.
//!
//! ```text
//! cargo run -p murmur-policies --release --example obstacle_onsets -- POLICY SCENARIO SEED [SEED...]
//! ```
//!
//! POLICY is anything `murmur run --policy` takes (a name or an actor weights file); set
//! `ONSET_STEPS` to print that many steps before each onset (default 12, 0: summary only).

mod play;

use murmur_policies::learned::argmax;
use murmur_policies::shield::{Clearance, SafetyCheck};
use murmur_world::action::direction;
use murmur_world::Observation;
use std::collections::VecDeque;

/// One robot at one step, before it acted.
struct Seen {
    step: u64,
    speed: f32,
    nearest: f32,
    closing: f32,
    action: usize,
    p: f32,
    safe_actions: usize,
    taken_safe: bool,
    flockmates_within_1m: usize,
}

fn main() {
    let shown: usize = std::env::var("ONSET_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(12);
    let keep = shown.max(30);
    // Steps before the onset at which the check first flagged the action taken (within
    // `keep`), and the largest probability: [sum, count] over all decisions and before onsets.
    let mut first_flag: Vec<usize> = Vec::new();
    let (mut p_all, mut p_before) = ([0.0f64; 2], [0.0f64; 2]);
    play::each_seed("obstacle_onsets", |seed, steps, r| {
        let n = r.world().len();
        let check = SafetyCheck::new(r.world().params(), Clearance::SHIELD);
        let mut history: Vec<VecDeque<Seen>> = (0..n).map(|_| VecDeque::new()).collect();
        let mut touching = vec![false; n];
        let mut obs = Observation::default();
        let mut before: Vec<(Observation, murmur_policies::shield::ActionSet)> = Vec::new();
        for k in 0..steps {
            before.clear();
            for i in 0..n {
                r.world().observe(i, &mut obs);
                let safe = check.safe_actions(&obs);
                before.push((obs.clone(), safe));
            }
            r.step();
            for (i, (o, safe)) in before.iter().enumerate() {
                let Some(dist) = r.distributions()[i] else {
                    continue;
                };
                let action = argmax(&dist);
                let (sector, &nearest) = o
                    .lidar
                    .iter()
                    .enumerate()
                    .min_by(|a, b| a.1.total_cmp(b.1))
                    .expect("a LiDAR has sectors");
                p_all[0] += f64::from(dist[action]);
                p_all[1] += 1.0;
                let h = &mut history[i];
                if h.len() == keep {
                    h.pop_front();
                }
                h.push_back(Seen {
                    step: k,
                    speed: o.v.length(),
                    nearest,
                    closing: o.v.dot(direction(sector)),
                    action,
                    p: dist[action],
                    safe_actions: safe.len(),
                    taken_safe: safe.contains(action),
                    flockmates_within_1m: o
                        .neighbors
                        .iter()
                        .filter(|nb| nb.rel_p.length() < 1.0)
                        .count(),
                });
                let c = r.world().obstacle_contacts()[i];
                if c && !touching[i] {
                    if shown > 0 {
                        println!("seed {seed} robot {i}: obstacle onset at step {k}");
                    }
                    for (back, s) in h.iter().rev().enumerate() {
                        if back < 10 {
                            p_before[0] += f64::from(s.p);
                            p_before[1] += 1.0;
                        }
                    }
                    if let Some(back) = h.iter().rev().position(|s| !s.taken_safe) {
                        // Count back to the first flagged step of the last unbroken run.
                        let run = h
                            .iter()
                            .rev()
                            .skip(back)
                            .take_while(|s| !s.taken_safe)
                            .count();
                        first_flag.push(back + run);
                    }
                    for s in h.iter().skip(h.len().saturating_sub(shown)) {
                        println!(
                            "  step {:>4}  |v| {:.3}  nearest {:.3}  closing {:+.3}  action {:>3} \
                             p {:.3}  safe {:>3}/130{}  flockmates < 1 m {}",
                            s.step,
                            s.speed,
                            s.nearest,
                            s.closing,
                            s.action,
                            s.p,
                            s.safe_actions,
                            if s.taken_safe { "" } else { " (taken unsafe)" },
                            s.flockmates_within_1m
                        );
                    }
                }
                touching[i] = c;
            }
        }
    });
    let onsets_flagged = first_flag.len();
    first_flag.sort_unstable();
    println!(
        "onsets with the action taken flagged within {keep} steps: {onsets_flagged}; first \
         flagged, steps before the onset: median {}, max {}",
        first_flag.get(onsets_flagged / 2).copied().unwrap_or(0),
        first_flag.last().copied().unwrap_or(0)
    );
    println!(
        "largest probability: {:.3} over all decisions, {:.3} over the 10 before an onset",
        p_all[0] / p_all[1].max(1.0),
        p_before[0] / p_before[1].max(1.0)
    );
}
