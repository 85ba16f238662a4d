//! Where a policy's contacts happen: play a scenario and split its contact onsets into
//! robot–robot pairs of one flock, pairs of two flocks, and robot–obstacle contacts, by the
//! time they begin (tenths of the episode), by the pair's closing speed at onset, and by
//! whether one of the pair was standing still after touching an obstacle (a robot that
//! touches one stops for the contact stop time; the robots behind it can run into it).
//!
//! ```text
//! cargo run -p murmur-policies --release --example contacts -- POLICY SCENARIO SEED [SEED...]
//! ```
//!
//! POLICY is anything `murmur run --policy` takes (a name or an actor weights file).

mod play;

use std::collections::HashSet;

fn main() {
    let bins = 10usize;
    // [same flock, two flocks, obstacle] onsets per tenth of the episode.
    let mut by_time = vec![[0u64; 3]; bins];
    // Closing speed at onset, pairs only: [same, two flocks] sums and counts.
    let mut closing = [(0.0f64, 0u64); 2];
    // Pair onsets where one robot of the pair was stopped at the step before: [same, two].
    let mut behind_stopped = [0u64; 2];
    play::each_seed("contacts", |seed, steps, r| {
        let (mut pairs, mut touching): (HashSet<(u32, u32)>, Vec<bool>) =
            (HashSet::new(), vec![false; r.world().len()]);
        let mut counts = [0u64; 3];
        let mut stopped = vec![false; r.world().len()];
        for k in 0..steps {
            r.step();
            let w = r.world();
            let bin = (k as usize * bins / steps as usize).min(bins - 1);
            let now: HashSet<(u32, u32)> = w.robot_contacts().iter().copied().collect();
            for &(i, j) in now.difference(&pairs) {
                let other = w.flocks()[i as usize] != w.flocks()[j as usize];
                let s = other as usize;
                by_time[bin][s] += 1;
                counts[s] += 1;
                let v = w.view();
                let (dp, dv) = (
                    v.p[j as usize] - v.p[i as usize],
                    v.v[j as usize] - v.v[i as usize],
                );
                let speed = -(dp.dot(dv)) / dp.length().max(1e-6);
                closing[s].0 += speed as f64;
                closing[s].1 += 1;
                if stopped[i as usize] || stopped[j as usize] {
                    behind_stopped[s] += 1;
                }
            }
            pairs = now;
            for (i, st) in stopped.iter_mut().enumerate() {
                *st = w.is_stopped(i);
            }
            for (i, &c) in w.obstacle_contacts().iter().enumerate() {
                if c && !touching[i] {
                    by_time[bin][2] += 1;
                    counts[2] += 1;
                }
                touching[i] = c;
            }
        }
        let m = r.world().metrics();
        println!(
            "seed {seed}: success {:.3}, onsets: one flock {}, two flocks {}, obstacle {}",
            m.success_rate, counts[0], counts[1], counts[2]
        );
    });
    println!("tenth  one-flock  two-flocks  obstacle");
    for (b, c) in by_time.iter().enumerate() {
        println!("{b:>5}  {:>9}  {:>10}  {:>8}", c[0], c[1], c[2]);
    }
    for ((name, (s, n)), b) in ["one flock", "two flocks"]
        .iter()
        .zip(closing)
        .zip(behind_stopped)
    {
        if n > 0 {
            println!(
                "{name}: closing speed at onset {:.3} m/s; {b} of {n} onsets with a robot \
                 stopped after an obstacle contact",
                s / n as f64
            );
        }
    }
}
