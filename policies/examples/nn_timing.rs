//! Timings of the learned policy and its trainer (release build):
//!
//! ```text
//! cargo run -p murmur-policies --release --example nn_timing -- inference
//! cargo run -p murmur-policies --release --example nn_timing -- minibatch
//! cargo run -p murmur-policies --release --example nn_timing -- train [BATCHES]
//! ```
//!
//! - `inference`: one robot's decision with 10 neighbours through `LearnedPolicy::act`
//!   (default network sizes), median/p90/p99 over 20 000 calls.
//! - `minibatch`: one PPO minibatch of 256 samples with 16 neighbours each — gather, actor
//!   and critic forward + backward in 2 shards on rayon's pool, gradient clipping and both
//!   Adam steps — through the trainer's own `ppo::update::update`.
//! - `train`: BATCHES (default 2) batches of the default training config (5 episodes ×
//!   500 steps × 30 robots of the `train` scenario), simulator in the loop; reports
//!   world-steps per hour and the rollout/update split.

use murmur_policies::nn::{ActorConfig, ActorNet, Adam, CriticConfig, FeatureScales, N_OWN};
use murmur_policies::ppo::update::{update, Learner, UpdateParams};
use murmur_policies::ppo::{train, Episode, TrainConfig};
use murmur_policies::{policy_rng, ActionSelection, LearnedPolicy, Policy};
use murmur_world::action::ActionDist;
use murmur_world::{Neighbor, Observation, Vec2, WorldParams, N_ACTIONS};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn percentiles(mut t: Vec<f64>) -> (f64, f64, f64) {
    t.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| t[((t.len() - 1) as f64 * p) as usize];
    (q(0.5), q(0.9), q(0.99))
}

fn random_dist(rng: &mut ChaCha8Rng) -> ActionDist {
    let mut d = [0.0f32; N_ACTIONS];
    for v in d.iter_mut() {
        *v = rng.random_range(0.0..1.0f32);
    }
    let s: f32 = d.iter().sum();
    d.iter_mut().for_each(|v| *v /= s);
    d
}

fn inference() {
    let net = ActorNet::new(&ActorConfig::default()).unwrap();
    let params = net.init(1);
    let scales = FeatureScales::from_params(&WorldParams::default());
    let mut pol = LearnedPolicy::from_params(&net, &params, scales, ActionSelection::Sample);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut r2 = |s: f32| Vec2::new(rng.random_range(-s..s), rng.random_range(-s..s));
    let obs = Observation {
        p: r2(5.0),
        v: r2(0.5),
        target_p: r2(5.0),
        target_v: r2(0.4),
        neighbors: (0..10)
            .map(|j| Neighbor {
                id: j,
                rel_p: r2(1.2),
                rel_v: r2(0.5),
            })
            .collect(),
        lidar: [1.5; 32],
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let dists: Vec<ActionDist> = (0..10).map(|_| random_dist(&mut rng)).collect();
    let mut prng = policy_rng(0, 0);
    for _ in 0..2000 {
        std::hint::black_box(pol.act(&obs, &dists, &mut prng));
    }
    let times: Vec<f64> = (0..20_000)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(pol.act(&obs, &dists, &mut prng));
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    let (p50, p90, p99) = percentiles(times);
    println!(
        "inference (1 robot, 10 neighbours, {} actor params): median {p50:.2} µs, p90 {p90:.2} µs, p99 {p99:.2} µs",
        net.n_params()
    );
    // As in a swarm of many agent processes on few cores: every decision finds the caches
    // filled by the other agents (here: 8 MiB written between calls, twice the L2 of this VM).
    let mut junk = vec![0u8; 8 << 20];
    let times: Vec<f64> = (0..2_000u32)
        .map(|k| {
            junk.iter_mut()
                .step_by(64)
                .for_each(|b| *b = b.wrapping_add(k as u8));
            std::hint::black_box(&junk);
            let t = Instant::now();
            std::hint::black_box(pol.act(&obs, &dists, &mut prng));
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    let (p50, p90, p99) = percentiles(times);
    println!("inference, cold caches (8 MiB touched between calls): median {p50:.2} µs, p90 {p90:.2} µs, p99 {p99:.2} µs");
}

/// 256 samples with 16 neighbours each, as one episode of 256 robots × 1 step.
fn synthetic_episode(samples: usize, nbrs: usize) -> Episode {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut ep = Episode {
        robots: samples,
        steps: 1,
        offsets: vec![0],
        ..Default::default()
    };
    for s in 0..samples {
        for _ in 0..nbrs {
            ep.nbr
                .extend((0..4).map(|_| rng.random_range(-1.0..1.0f32)));
            ep.key_rows.push(rng.random_range(0..samples as u32));
        }
        ep.offsets.push(((s + 1) * nbrs) as u32);
        ep.own
            .extend((0..N_OWN).map(|_| rng.random_range(-1.0..1.0f32)));
        ep.dists.extend_from_slice(&random_dist(&mut rng));
        ep.actions.push(rng.random_range(0..N_ACTIONS as u8));
        ep.logp.push(-(N_ACTIONS as f32).ln());
        ep.active.push(true);
        ep.advantages.push(rng.random_range(-1.0..1.0f32));
        ep.returns.push(rng.random_range(90.0..110.0f32));
    }
    ep
}

fn minibatch() {
    let actor = ActorNet::new(&ActorConfig::default()).unwrap();
    let critic = murmur_policies::ppo::ValueFn::new(&CriticConfig::default(), 1).unwrap();
    let mut ap = actor.init(1);
    let mut cp = critic.init(2);
    let mut aa = Adam::new(actor.n_params(), Default::default());
    let mut ca = Adam::new(critic.n_params(), Default::default());
    // 20 minibatches per update call, so the shard buffers are warm as in training.
    const MINIBATCHES: usize = 20;
    let eps = vec![synthetic_episode(256 * MINIBATCHES, 16)];
    let up = UpdateParams {
        epochs: 1,
        minibatch: 256,
        shards: 2,
        clip: 0.2,
        entropy_coef: 0.001,
        value_coef: 0.5,
        max_grad_norm: 0.5,
        lr: 5e-4,
        demo_sigma: 0.0,
    };
    let mut run = |seed| {
        let t = Instant::now();
        let st = update(
            Learner {
                actor: &actor,
                actor_params: &mut ap,
                teachers: Vec::new(),
                actor_adam: &mut aa,
                critic: &critic,
                critic_params: &mut cp,
                critic_adam: &mut ca,
            },
            &eps,
            (100.0, 5.0),
            &up,
            seed,
        );
        assert_eq!(st.minibatches, MINIBATCHES as u64);
        t.elapsed().as_secs_f64() * 1e3 / MINIBATCHES as f64
    };
    run(0);
    let times: Vec<f64> = (1..21).map(run).collect();
    let (p50, p90, p99) = percentiles(times);
    println!(
        "PPO minibatch (mean of {MINIBATCHES} per update; 256 samples × 16 neighbours, actor {} + critic {} params, 2 shards on {} threads): \
         median {p50:.2} ms, p90 {p90:.2} ms, p99 {p99:.2} ms",
        actor.n_params(),
        critic.n_params(),
        rayon::current_num_threads()
    );
}

fn train_throughput(batches: u64) {
    let cfg = TrainConfig {
        episodes: 5 * batches,
        checkpoint_every: 1000,
        ..Default::default()
    };
    let out = std::env::temp_dir().join(format!("murmur-nn-timing-{}", std::process::id()));
    let t = Instant::now();
    let s = train(&cfg, &out, None, &|p| {
        println!(
            "batch {}: {} world steps, rollout {:.1} s, update {:.1} s ({} minibatches), mean reward {:.4}, {:.0} world-steps/h",
            p.batch,
            p.world_steps,
            p.rollout_secs,
            p.update_secs,
            p.update.minibatches,
            p.mean_reward,
            p.world_steps_per_hour
        )
    })
    .unwrap();
    println!(
        "training throughput: {} world steps in {:.1} s = {:.0} world-steps/hour ({} threads)",
        s.world_steps,
        t.elapsed().as_secs_f64(),
        s.world_steps_per_hour,
        rayon::current_num_threads()
    );
    std::fs::remove_dir_all(out).ok();
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("inference") => inference(),
        Some("minibatch") => minibatch(),
        Some("train") => train_throughput(args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2)),
        _ => {
            inference();
            minibatch();
        }
    }
}
