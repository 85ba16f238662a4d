//! Play a learned policy on a scenario and print the paper's metrics, beside Olfati-Saber:
//!
//! ```text
//! cargo run -p murmur-policies --release --example eval_learned -- WEIGHTS [SCENARIO] [EPISODES]
//! ```
//!
//! The loop is the in-process lock-step loop of `Rollout` (each robot reads its neighbours'
//! distributions of the previous step, uniform at the first) with one `LearnedPolicy` per
//! robot, sharing the loaded weights.

use murmur_policies::{decide, policy_rng, ActionSelection, LearnedPolicy, Rollout};
use murmur_world::action::{self, ActionDist};
use murmur_world::{Metrics, Observation, Scenario, Vec2, World};
use std::path::Path;

fn play(world: &mut World, steps: u64, weights: &Path, sel: ActionSelection, seed: u64) -> Metrics {
    let shared = LearnedPolicy::load_shared(weights).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    let n = world.len();
    let mut pols: Vec<LearnedPolicy> = (0..n)
        .map(|_| LearnedPolicy::new(shared.clone(), sel))
        .collect();
    let mut rngs: Vec<_> = (0..n as u32).map(|i| policy_rng(seed, i)).collect();
    let mut dists: Vec<ActionDist> = vec![action::uniform(); n];
    let mut next = dists.clone();
    let mut acc = vec![Vec2::ZERO; n];
    let mut obs = Observation::default();
    let a_max = world.params().physics.a_max;
    for _ in 0..steps {
        for i in 0..n {
            world.observe(i, &mut obs);
            let nd: Vec<ActionDist> = obs
                .neighbors
                .iter()
                .map(|nb| dists[nb.id as usize])
                .collect();
            let d = decide(&mut pols[i], &obs, &nd, &mut rngs[i], a_max);
            next[i] = d.dist;
            acc[i] = d.accel;
        }
        std::mem::swap(&mut dists, &mut next);
        world.step(&acc);
    }
    world.metrics()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(weights) = args.first() else {
        eprintln!("usage: eval_learned WEIGHTS [SCENARIO] [EPISODES]");
        std::process::exit(2)
    };
    let scenario = args.get(1).map_or("train", String::as_str);
    let episodes: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let sc = Scenario::load(scenario).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(1)
    });
    println!(
        "{scenario}: {} robots, {} steps, {episodes} episodes (seeds 1000..)",
        sc.robots(),
        sc.steps
    );
    let mut rows: Vec<(&str, Vec<Metrics>)> = vec![
        ("learned/sample", vec![]),
        ("learned/greedy", vec![]),
        ("olfati-saber", vec![]),
    ];
    for e in 0..episodes {
        let seed = 1000 + e;
        rows[0].1.push(play(
            &mut sc.build(seed).unwrap(),
            sc.steps,
            weights.as_ref(),
            ActionSelection::Sample,
            seed,
        ));
        rows[1].1.push(play(
            &mut sc.build(seed).unwrap(),
            sc.steps,
            weights.as_ref(),
            ActionSelection::Greedy,
            seed,
        ));
        let mut r = Rollout::new(sc.build(seed).unwrap(), "olfati-saber", seed).unwrap();
        for _ in 0..sc.steps {
            r.step();
        }
        rows[2].1.push(r.world().metrics());
    }
    println!("policy            success  order   tracking  collisions");
    for (name, ms) in &rows {
        let k = ms.len() as f64;
        let m = |f: &dyn Fn(&Metrics) -> f64| ms.iter().map(f).sum::<f64>() / k;
        println!(
            "{name:<16}  {:.3}    {:.3}   {:.2}      {:.1}",
            m(&|x| x.success_rate),
            m(&|x| x.order),
            m(&|x| x.tracking),
            m(&|x| x.collisions as f64)
        );
    }
}
