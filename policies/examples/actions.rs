//! Which actions a policy takes: play a scenario and count the chosen action's kind (braking,
//! velocity tracking, or a discrete acceleration of each magnitude), how sure the policy is
//! (its largest probability), and how often a robot changes its discrete direction from one
//! step to the next by more than 90°, beside the episode's order Φo.
//!
//! ```text
//! cargo run -p murmur-policies --release --example actions -- POLICY SCENARIO SEED [SEED...]
//! ```
//!
//! POLICY is anything `murmur run --policy` takes (a name or an actor weights file). The
//! chosen action is the distribution's argmax, as `murmur run` decides.

mod play;

use murmur_policies::learned::argmax;
use murmur_world::action::{ACTION_BRAKE, ACTION_FOLLOW, MAGNITUDES, N_DIRECTIONS};

fn main() {
    // brake, follow, then one per magnitude.
    let mut kinds = [0u64; 2 + MAGNITUDES.len()];
    let (mut sure, mut turns, mut discrete_pairs, mut decisions) = (0.0f64, 0u64, 0u64, 0u64);
    let mut orders = Vec::new();
    play::each_seed("actions", |_, steps, r| {
        let mut last: Vec<Option<usize>> = vec![None; r.world().len()];
        for _ in 0..steps {
            r.step();
            for (i, d) in r.distributions().iter().enumerate() {
                let Some(d) = d else { continue };
                let k = argmax(d);
                decisions += 1;
                sure += d[k] as f64;
                let kind = match k {
                    ACTION_BRAKE => 0,
                    ACTION_FOLLOW => 1,
                    k => 2 + k / N_DIRECTIONS,
                };
                kinds[kind] += 1;
                let dir = (k < ACTION_BRAKE).then_some(k % N_DIRECTIONS);
                if let (Some(a), Some(b)) = (last[i], dir) {
                    discrete_pairs += 1;
                    let diff = a.abs_diff(b).min(N_DIRECTIONS - a.abs_diff(b));
                    turns += (diff > N_DIRECTIONS / 4) as u64;
                }
                last[i] = dir;
            }
        }
        orders.push(r.world().metrics().order);
    });
    let share = |c: u64| 100.0 * c as f64 / decisions.max(1) as f64;
    println!(
        "{} decisions; order Φo {:.3}",
        decisions,
        orders.iter().sum::<f64>() / orders.len() as f64
    );
    println!(
        "brake {:.1} %, follow {:.1} %",
        share(kinds[0]),
        share(kinds[1])
    );
    for (m, &c) in MAGNITUDES.iter().zip(&kinds[2..]) {
        println!("|a| = {m} m/s²: {:.1} %", share(c));
    }
    println!(
        "mean largest probability {:.3}; direction turns > 90° between consecutive discrete \
         actions {:.1} %",
        sure / decisions.max(1) as f64,
        100.0 * turns as f64 / discrete_pairs.max(1) as f64
    );
}
