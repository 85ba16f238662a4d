//! Criterion micro-benchmarks of the in-process simulator on the paper's largest grid cell
//! (50 robots, 50 obstacles). Throughput is reported in robot-steps per second.
//!
//! - `world_only`: `World::step` alone — integration, neighbour grid, LiDAR sectors,
//!   contacts, GRF energies and rewards, metrics, trajectory hash — driven by the cheap
//!   velocity-tracking rule a = v_c - v, so the policy costs nothing.
//! - `world_only_parallel`: the same with the LiDAR pass on rayon's pool (2 cores).
//! - `with_olfati_saber`: a whole in-process step, Olfati-Saber deciding for every robot.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use murmur_policies::Rollout;
use murmur_world::{Overrides, Scenario, Vec2, World};
use std::time::{Duration, Instant};

const ROBOTS: usize = 50;
const OBSTACLES: usize = 50;
const EPISODE: u64 = 500;

fn world(seed: u64) -> World {
    let mut s = Scenario::load("paper-grid").expect("built-in scenario");
    s.apply(&Overrides {
        robots: Some(ROBOTS),
        obstacles: Some(OBSTACLES),
        steps: None,
    })
    .expect("valid overrides");
    s.build(seed).expect("scenario builds")
}

/// Time `iters` steps, starting a new episode every `EPISODE` steps (not timed).
fn time_world(iters: u64, parallel: bool) -> Duration {
    let mut total = Duration::ZERO;
    let mut done = 0;
    let mut seed = 1;
    while done < iters {
        let mut w = world(seed);
        w.set_parallel(parallel);
        seed += 1;
        let mut acc = vec![Vec2::ZERO; w.len()];
        let steps = EPISODE.min(iters - done);
        let start = Instant::now();
        for _ in 0..steps {
            let targets = w.targets();
            for (i, a) in acc.iter_mut().enumerate() {
                *a = targets[w.flocks()[i] as usize].v - w.velocities()[i];
            }
            w.step(std::hint::black_box(&acc));
        }
        total += start.elapsed();
        done += steps;
    }
    total
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("paper-grid 50 robots 50 obstacles");
    g.throughput(Throughput::Elements(ROBOTS as u64));
    g.bench_function("world_only", |b| {
        b.iter_custom(|iters| time_world(iters, false))
    });
    g.bench_function("world_only_parallel", |b| {
        b.iter_custom(|iters| time_world(iters, true))
    });
    g.bench_function("with_olfati_saber", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            let mut done = 0;
            let mut seed = 1;
            while done < iters {
                let mut r = Rollout::new(world(seed), "olfati-saber", seed).expect("policy");
                seed += 1;
                let steps = EPISODE.min(iters - done);
                let start = Instant::now();
                for _ in 0..steps {
                    r.step();
                }
                total += start.elapsed();
                done += steps;
            }
            total
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
