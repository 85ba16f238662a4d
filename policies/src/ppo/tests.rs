//! Tiny end-to-end training runs.
use crate::OneLine;

use super::*;
use crate::nn::{load_actor, load_critic, ActorConfig, CriticConfig, Variant};
use crate::{ActionSelection, LearnedPolicy};
use murmur_world::{RobotInit, Vec2, World, WorldParams};
use std::cell::RefCell;

use crate::scratch::tmp;

/// 4 robots, 30 steps, 2 episodes per batch, 1 epoch, small networks.
fn tiny() -> TrainConfig {
    TrainConfig {
        seed: 11,
        robots: Some(4),
        obstacles: Some(4),
        steps: Some(30),
        episodes: 4,
        episodes_per_batch: 2,
        minibatch: 32,
        epochs: 1,
        checkpoint_every: 1,
        actor: ActorConfig {
            nbr_embed: 16,
            value_dim: 16,
            own_embed: 16,
            hidden: vec![32],
            ..Default::default()
        },
        critic: CriticConfig {
            nbr_embed: 8,
            own_embed: 16,
            hidden: vec![32],
            state_embed: None,
        },
        ..Default::default()
    }
}

fn rows(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(String::from)
        .collect()
}

/// A CSV row without its last column (the wall time).
fn without_wall(row: &str) -> &str {
    &row[..row.rfind(',').unwrap()]
}

#[test]
fn tiny_run_learns_writes_its_curve_and_a_loadable_policy() {
    let cfg = tiny();
    let out = tmp("tiny");
    let seen = RefCell::new(Vec::new());
    let summary = train(&cfg, &out, None, &|p| seen.borrow_mut().push(p.clone())).unwrap();
    let seen = seen.into_inner();
    assert_eq!(seen.len(), 2);
    for p in &seen {
        let u = &p.update;
        for (name, v) in [
            ("policy_loss", u.policy_loss),
            ("value_loss", u.value_loss),
            ("entropy", u.entropy),
            ("approx_kl", u.approx_kl),
            ("grad_norm_actor", u.grad_norm_actor),
        ] {
            assert!(v.is_finite(), "{name} = {v}");
        }
        assert!(u.minibatches >= 7, "240 samples in minibatches of 32");
        assert!(
            u.entropy > 4.0,
            "a fresh policy is nearly uniform: {}",
            u.entropy
        );
        assert!(u.grad_norm_actor > 0.0 && u.grad_norm_critic > 0.0);
        assert!(p.mean_reward > 0.0 && p.mean_reward.is_finite());
    }
    assert_eq!(summary.episodes, 4);
    assert_eq!(summary.batches, 2);
    assert_eq!(summary.world_steps, 120);
    // The weights moved away from the initialisation.
    let s = setup(&cfg).unwrap();
    let init = initial_state(&cfg, &s.actor, &s.critic);
    let trained = load_actor(&summary.weights).unwrap();
    let critic = load_critic(&summary.critic).unwrap();
    // Past the own-feature encoders (whose columns for inputs that stay 0 here — the
    // other-flock slots, `stopped` — rightly get no gradient), most weights moved.
    let moved = |layout: &crate::nn::param::ParamLayout, a: &[f32], b: &[f32]| {
        let own = layout.get("own_embed.weight").unwrap().range();
        let rest = (0..a.len()).filter(|k| !own.contains(k));
        let n = rest.clone().count();
        (rest.filter(|&k| a[k] != b[k]).count(), n)
    };
    let (m, n) = moved(&s.actor.layout, &trained.params, &init.actor_params);
    assert!(m > n / 2, "actor: {m} of {n} moved");
    let (m, n) = moved(&s.critic.layout(), &critic.params, &init.critic_params);
    assert!(m > n / 2, "critic: {m} of {n} moved");
    assert_eq!(trained.metadata["trained_episodes"], "4");
    // Curve: header + one row per episode with increasing world steps.
    let curve = rows(&out.join("curve.csv"));
    assert_eq!(curve[0], CURVE_HEADER);
    assert_eq!(curve.len(), 5);
    for (k, row) in curve[1..].iter().enumerate() {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f.len(), CURVE_HEADER.split(',').count());
        assert_eq!(f[0], (k + 1).to_string());
        assert_eq!(f[2], (30 * (k + 1)).to_string());
        let r: f64 = f[3].parse().unwrap();
        assert!(r > 0.0 && r < 10.0, "reward {r}");
    }
    let updates = rows(&out.join("updates.csv"));
    assert_eq!(updates.len(), 3);
    assert_eq!(updates[0], UPDATES_HEADER);
    // The written policy plays.
    let mut pol = LearnedPolicy::load(&summary.weights, ActionSelection::Greedy).unwrap();
    let mut world = s.mix[0].0.build(5).unwrap();
    let mut obs = murmur_world::Observation::default();
    world.observe(0, &mut obs);
    let dists = vec![murmur_world::action::uniform(); obs.neighbors.len()];
    let d = crate::decide(&mut pol, &obs, &dists, &mut crate::policy_rng(0, 0), 1.0);
    assert!((d.dist.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    world.step(&vec![d.accel; world.len()]);
}

#[test]
fn resuming_continues_bit_identically_whatever_the_thread_count() {
    let cfg = TrainConfig {
        threads: 2,
        ..tiny()
    };
    let a = tmp("resume-a");
    let sa = train(&cfg, &a, None, &|_| {}).unwrap();
    let ckpt = a.join("checkpoints").join("batch-000001");
    assert!(ckpt.join("state.json").exists());
    // Resume from the first checkpoint into another directory, on one thread.
    let b = tmp("resume-b");
    let cfg_b = TrainConfig { threads: 1, ..cfg };
    let batches = RefCell::new(Vec::new());
    let sb = train(&cfg_b, &b, Some(&ckpt), &|p| {
        batches.borrow_mut().push(p.batch)
    })
    .unwrap();
    assert_eq!(
        batches.into_inner(),
        vec![2],
        "only the second batch is trained"
    );
    assert_eq!((sb.episodes, sb.world_steps), (sa.episodes, sa.world_steps));
    assert_eq!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sb.weights).unwrap().params,
        "actor weights differ after resuming"
    );
    assert_eq!(
        load_critic(&sa.critic).unwrap().params,
        load_critic(&sb.critic).unwrap().params
    );
    // Optimiser state and counters agree too.
    let s = setup(&cfg_b).unwrap();
    let load = |d: &Path| {
        let mut st = TrainState::load(
            &d.join("checkpoints").join("batch-000002"),
            cfg_b.algorithm,
            &s.actor,
            &s.critic,
            &s.scales,
            cfg_b.adam,
        )
        .unwrap();
        st.wall_secs = 0.0;
        st
    };
    assert_eq!(load(&a), load(&b));
    let (ca, cb) = (rows(&a.join("curve.csv")), rows(&b.join("curve.csv")));
    assert_eq!(ca.len(), 5);
    assert_eq!(
        ca.iter().map(|r| without_wall(r)).collect::<Vec<_>>(),
        cb.iter().map(|r| without_wall(r)).collect::<Vec<_>>()
    );
    // Resuming a finished run trains nothing.
    let done = a.join("checkpoints").join("batch-000002");
    let c = tmp("resume-c");
    let sc = train(&cfg_b, &c, Some(&done), &|_| panic!("nothing to train")).unwrap();
    assert_eq!(sc.episodes, 4);
    assert_eq!(rows(&c.join("curve.csv")).len(), 5);
    // A checkpoint of other networks is refused with a clear error.
    let mut other = cfg_b.clone();
    other.actor.hidden = vec![16];
    let e = train(&other, &tmp("resume-d"), Some(&ckpt), &|_| {})
        .unwrap_err()
        .one_line();
    assert!(
        e.contains("actor shape") && e.contains("batch-000001"),
        "{e}"
    );
}

#[test]
fn the_obstacle_margin_is_trained_with_written_and_may_change_on_resume() {
    let cfg = TrainConfig {
        lidar_margin: 0.05,
        ..tiny()
    };
    let a = tmp("margin-a");
    let sa = train(&cfg, &a, None, &|_| {}).unwrap();
    assert_eq!(load_actor(&sa.weights).unwrap().scales.lidar_margin, 0.05);
    // The features the run collected were read with the margin: another margin, another run.
    let p = tmp("margin-plain");
    let plain = train(&tiny(), &p, None, &|_| {}).unwrap();
    assert_ne!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&plain.weights).unwrap().params
    );
    // A stage may resume with another margin (fine-tuning under inflation).
    let ckpt = a.join("checkpoints").join("batch-000001");
    let wider = TrainConfig {
        lidar_margin: 0.1,
        ..cfg.clone()
    };
    let b = tmp("margin-b");
    let sb = train(&wider, &b, Some(&ckpt), &|_| {}).unwrap();
    assert_eq!(load_actor(&sb.weights).unwrap().scales.lidar_margin, 0.1);
    // Out of range: refused by the config's check.
    for (m, want) in [
        (-0.1, "lidar_margin must be in [0, 1]"),
        (f64::NAN, "lidar_margin"),
    ] {
        let bad = TrainConfig {
            lidar_margin: m,
            ..tiny()
        };
        let e = bad.validate().unwrap_err().one_line();
        assert!(e.contains(want), "{m}: {e}");
    }
}

#[test]
fn ablations_train_too() {
    let mut cfg = tiny();
    cfg.episodes = 2;
    cfg.reward = RewardMode::Global;
    cfg.actor.variant = Variant::Ppo;
    let out = tmp("ablation");
    let s = train(&cfg, &out, None, &|p| {
        assert!(p.update.policy_loss.is_finite() && p.update.value_loss.is_finite())
    })
    .unwrap();
    let l = load_actor(&s.weights).unwrap();
    assert_eq!(l.net.cfg.variant, Variant::Ppo);
    assert!(l.net.attn.query.is_none());
    // Global reward: every robot of a step got exp(-H), so mean_reward = global_reward.
    let curve = rows(&out.join("curve.csv"));
    for row in &curve[1..] {
        let f: Vec<f64> = row.split(',').map(|x| x.parse().unwrap()).collect();
        assert!((f[3] - f[5]).abs() < 1e-5, "{row}");
    }
}

#[test]
fn bad_configs_are_errors() {
    let mut cfg = tiny();
    cfg.scenario = "no-such-scenario".into();
    let e = train(&cfg, &tmp("bad"), None, &|_| {})
        .unwrap_err()
        .one_line();
    assert!(e.contains("no-such-scenario"), "{e}");
    let mut cfg = tiny();
    cfg.robots = Some(0);
    assert!(train(&cfg, &tmp("bad"), None, &|_| {})
        .unwrap_err()
        .one_line()
        .contains("--robots"));
    let e = train(
        &tiny(),
        &tmp("bad"),
        Some(Path::new("/nonexistent/ckpt")),
        &|_| {},
    )
    .unwrap_err()
    .one_line();
    assert!(e.contains("/nonexistent/ckpt"), "{e}");
}

#[test]
fn the_mixture_draws_every_entry_within_its_ranges_and_checks_them() {
    let mut cfg = tiny();
    cfg.robots = None;
    cfg.obstacles = None;
    cfg.mix = vec![
        config::MixEntry {
            robots: Some([3, 5]),
            obstacles: Some([0, 2]),
            ..config::MixEntry::of("train")
        },
        config::MixEntry {
            weight: 3,
            robots: Some([6, 6]),
            obstacles: Some([4, 4]),
            collision_penalty: Some(2.5),
            obstacle_penalty: Some(7.0),
            ..config::MixEntry::of("paper-grid")
        },
    ];
    let s = setup(&cfg).unwrap();
    let (mut train_eps, mut grid_eps) = (0, 0);
    for e in 0..40u64 {
        let spec = s.episode_of_run(&cfg, e).unwrap();
        let (w, reward) = (&spec.world, spec.reward);
        let penalties = (reward.collision_penalty, reward.obstacle_penalty);
        assert_eq!(spec.steps, 30);
        if w.len() == 6 && w.scene().obstacles.len() == 4 {
            assert_eq!(penalties, (2.5, 7.0), "the entry's own penalties");
            grid_eps += 1;
        } else {
            let c = cfg.collision_penalty as f32;
            assert_eq!(penalties, (c, c), "the config's penalty, for obstacles too");
            assert!((3..=5).contains(&w.len()), "{} robots", w.len());
            assert!(w.scene().obstacles.len() <= 2);
            train_eps += 1;
        }
    }
    assert!(train_eps >= 3 && grid_eps >= 20, "{train_eps} / {grid_eps}");
    // Stratified: every 4 consecutive episodes (Σweight) are 1 train + 3 paper-grid, in
    // slot order, whatever their seeds.
    let mut strat = cfg.clone();
    strat.mix_draw = config::MixDraw::Stratified;
    let e = setup(&strat).err().unwrap().one_line();
    assert!(
        e.contains("episodes_per_batch a multiple of the [[mix]] weights' sum 4, got 2"),
        "{e}"
    );
    strat.episodes_per_batch = 4;
    let s2 = setup(&strat).unwrap();
    for e in 0..12u64 {
        let w = s2.episode_of_run(&strat, e).unwrap().world;
        let grid = w.len() == 6 && w.scene().obstacles.len() == 4;
        assert_eq!(grid, e % 4 != 0, "episode {e}: {} robots", w.len());
    }
    // The same episode seed gives the same world.
    let a = s.episode(&cfg, 5, 77).unwrap().world;
    let b = s.episode(&cfg, 5, 77).unwrap().world;
    assert_eq!(a.positions(), b.positions());
    // Bad mixtures are errors naming the entry.
    cfg.mix[1].robots = Some([5, 2]);
    let e = setup(&cfg).err().unwrap().one_line();
    assert!(e.contains("mix[1].robots"), "{e}");
    cfg.mix[1].robots = Some([2, 2]);
    cfg.mix[1].collision_penalty = Some(-1.0);
    let e = setup(&cfg).err().unwrap().one_line();
    assert!(e.contains("mix[1].collision_penalty"), "{e}");
    cfg.mix[1].collision_penalty = None;
    cfg.mix[1].obstacle_penalty = Some(f64::NAN);
    let e = setup(&cfg).err().unwrap().one_line();
    assert!(e.contains("mix[1].obstacle_penalty"), "{e}");
    cfg.mix[1].obstacle_penalty = None;
    cfg.mix[1].scenario = "no-such-scenario".into();
    assert!(setup(&cfg).is_err());
}

#[test]
fn the_collision_penalty_lowers_exactly_the_rewards_of_touching_robots() {
    // Six robots on a line 0.25 m apart (closer than 2r = 0.3) and one obstacle at its end:
    // contacts certainly happen, with robots and with the obstacle.
    let cfg = tiny();
    let s = setup(&cfg).unwrap();
    let world = || {
        use murmur_world::obstacle::{Obstacle, ObstacleSpec, StaticScene};
        use murmur_world::target::{Target, TargetSpec};
        let robots: Vec<RobotInit> = (0..6)
            .map(|k| RobotInit {
                p: Vec2::new(0.25 * k as f32, 0.0),
                v: Vec2::ZERO,
                flock: 0,
            })
            .collect();
        let ball = Obstacle::new(ObstacleSpec::Circle {
            center: [1.55, 0.0],
            radius: 0.2,
        })
        .unwrap();
        let scene = StaticScene::new(vec![ball], None);
        let target = Target::new(&TargetSpec::Line {
            start: [0.6, 0.0],
            velocity: [0.0, 0.0],
        })
        .unwrap();
        World::new(WorldParams::default(), scene, None, vec![target], &robots).unwrap()
    };
    let params = s.actor.init(1);
    let run = |collision: f32, obstacle: f32| {
        rollout::collect(
            world(),
            30,
            &s.actor,
            &params,
            &s.scales,
            rollout::RewardSpec {
                mode: RewardMode::Local,
                collision_penalty: collision,
                obstacle_penalty: obstacle,
            },
            rollout::Behaviour::Sample,
            9,
            None,
            None,
        )
    };
    let (plain, penalised) = (run(0.0, 0.0), run(0.5, 2.0));
    // Same trajectory (the penalty only changes what is learned), same local rewards.
    assert_eq!(plain.actions, penalised.actions);
    assert_eq!(plain.mean_local_reward, penalised.mean_local_reward);
    // Re-derive the touching robots step by step and check every reward.
    let mut w = world();
    let n = w.len();
    let mut before = vec![false; n];
    let (mut robot_hits, mut obstacle_hits) = (0, 0);
    for t in 0..30 {
        let accels: Vec<Vec2> = (0..n)
            .map(|i| {
                let k = plain.actions[t * n + i] as usize;
                let (v, tv) = {
                    let mut o = murmur_world::Observation::default();
                    w.observe(i, &mut o);
                    (o.v, o.target_v)
                };
                murmur_world::action::decode(k, v, tv).clamp_length_max(1.0)
            })
            .collect();
        w.step(&accels);
        let onset: Vec<bool> = w
            .obstacle_contacts()
            .iter()
            .zip(&before)
            .map(|(&now, &b)| now && !b)
            .collect();
        before.copy_from_slice(w.obstacle_contacts());
        let mut touching = vec![false; n];
        for &(i, j) in w.robot_contacts() {
            touching[i as usize] = true;
            touching[j as usize] = true;
        }
        for i in 0..n {
            // The larger of the two when both happen at one step.
            let want = if onset[i] {
                2.0
            } else if touching[i] {
                0.5
            } else {
                0.0
            };
            robot_hits += touching[i] as usize;
            obstacle_hits += onset[i] as usize;
            let d = plain.rewards[t * n + i] - penalised.rewards[t * n + i];
            assert!((d - want).abs() < 1e-6, "step {t} robot {i}: {d}");
        }
    }
    assert!(
        robot_hits > 0 && obstacle_hits > 0,
        "the test scene must produce both contacts ({robot_hits}, {obstacle_hits})"
    );
}

/// [`tiny`] for `algorithm`, with its algorithm's parts as small.
fn tiny_for(algorithm: Algorithm) -> TrainConfig {
    let mut c = tiny();
    c.algorithm = algorithm;
    if algorithm != Algorithm::Ppo {
        c.reward = RewardMode::Global;
    }
    match algorithm {
        Algorithm::Mappo => c.critic.state_embed = Some(8),
        Algorithm::Ippo => c.ippo.critics = 3,
        Algorithm::Qmix => {
            c.qmix = crate::qmix::QmixConfig {
                mixer: crate::nn::MixerConfig {
                    state_embed: 8,
                    embed: 8,
                },
                buffer_episodes: 3,
                minibatch_steps: 4,
                target_update: 5,
                epsilon_anneal_steps: 60,
                ..Default::default()
            }
        }
        Algorithm::Ppo => {}
    }
    c
}

#[test]
fn every_algorithm_trains_a_loadable_policy_and_resumes_bit_identically() {
    for algorithm in [
        Algorithm::Ppo,
        Algorithm::Mappo,
        Algorithm::Ippo,
        Algorithm::Qmix,
    ] {
        let name = algorithm.name();
        let cfg = TrainConfig {
            threads: 2,
            ..tiny_for(algorithm)
        };
        let a = tmp(&format!("algo-{name}-a"));
        let sa = train(&cfg, &a, None, &|p| {
            let u = &p.update;
            assert!(
                u.value_loss.is_finite() && u.policy_loss.is_finite() && u.minibatches > 0,
                "{name}: {u:?}"
            );
            assert!(
                u.grad_norm_actor > 0.0 && u.grad_norm_critic > 0.0,
                "{name}: {u:?}"
            );
        })
        .unwrap();
        assert_eq!(sa.episodes, 4, "{name}");
        let l = load_actor(&sa.weights).unwrap();
        assert_eq!(l.metadata["algorithm"], name);
        assert!(sa.critic.exists(), "{name}: {}", sa.critic.display());
        // The written policy plays (greedy, decentralized, from local observations).
        let mut pol = LearnedPolicy::load(&sa.weights, ActionSelection::Greedy).unwrap();
        let s = setup(&cfg).unwrap();
        assert_eq!(
            s.critic.load(&sa.critic, &s.scales).unwrap().0.len(),
            s.critic.n_params()
        );
        let world = s.mix[0].0.build(5).unwrap();
        let mut obs = murmur_world::Observation::default();
        world.observe(0, &mut obs);
        let dists = vec![murmur_world::action::uniform(); obs.neighbors.len()];
        let d = crate::decide(&mut pol, &obs, &dists, &mut crate::policy_rng(0, 0), 1.0);
        assert!((d.dist.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{name}");
        // Resume from the first checkpoint on one thread: the same run.
        let b = tmp(&format!("algo-{name}-b"));
        let cfg_b = TrainConfig { threads: 1, ..cfg };
        let ckpt = a.join("checkpoints").join("batch-000001");
        let sb = train(&cfg_b, &b, Some(&ckpt), &|_| {}).unwrap();
        assert_eq!(
            load_actor(&sa.weights).unwrap().params,
            load_actor(&sb.weights).unwrap().params,
            "{name}: actor weights differ after resuming"
        );
        let critic_params = |p: &Path| s.critic.load(p, &s.scales).unwrap().0;
        assert!(
            critic_params(&sa.critic) == critic_params(&sb.critic),
            "{name}: {} differs after resuming",
            sa.critic.display()
        );
        let load = |d: &Path| {
            let mut st = TrainState::load(
                &d.join("checkpoints").join("batch-000002"),
                algorithm,
                &s.actor,
                &s.critic,
                &s.scales,
                cfg_b.adam,
            )
            .unwrap();
            st.wall_secs = 0.0;
            st
        };
        let (la, lb) = (load(&a), load(&b));
        assert_eq!(la.qmix.is_some(), algorithm == Algorithm::Qmix);
        assert!(la == lb, "{name}: checkpoints differ");
        for file in ["curve.csv", "updates.csv"] {
            let strip = |d: &Path| -> Vec<String> {
                rows(&d.join(file))
                    .iter()
                    .map(|r| {
                        // Drop the timing columns (rollout_s, update_s, wall_s / wall_s).
                        let f: Vec<&str> = r.split(',').collect();
                        let keep = if file == "curve.csv" {
                            f.len() - 1
                        } else {
                            f.len() - 3
                        };
                        f[..keep].join(",")
                    })
                    .collect()
            };
            assert_eq!(strip(&a), strip(&b), "{name}: {file}");
        }
        // Another algorithm's checkpoint is refused.
        if algorithm != Algorithm::Ppo {
            let e = train(&tiny(), &tmp("algo-x"), Some(&ckpt), &|_| {})
                .unwrap_err()
                .one_line();
            assert!(e.contains(&format!("algorithm = \"{name}\"")), "{e}");
        }
    }
}

#[test]
fn a_teacher_pulls_the_policy_towards_it_and_resumes_bit_identically() {
    // The single-flock actor (a file) as the teacher of a tiny one: a strong pull closes the KL.
    let cfg = TrainConfig {
        teacher: Some(
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/weights/ppo-aa-checkpoint/actor.safetensors"
            )
            .into(),
        ),
        teacher_coef: 5.0,
        lr: 2e-3,
        episodes: 8,
        ..tiny()
    };
    let a = tmp("teacher-a");
    let sa = train(&cfg, &a, None, &|p| {
        assert!(p.update.teacher_kl > 0.0 && p.update.teacher_pulled > 0.0)
    })
    .unwrap();
    let rows_a = rows(&a.join(TEACHER_CSV));
    assert_eq!(rows_a[0], TEACHER_HEADER);
    assert_eq!(rows_a.len(), 5);
    let kl = |r: &str| r.split(',').nth(1).unwrap().parse::<f64>().unwrap();
    let (first, last) = (kl(&rows_a[1]), kl(&rows_a[4]));
    assert!(last < 0.8 * first, "KL to the teacher {first} -> {last}");
    // Resumed from batch 2 (whose checkpoint holds teacher.csv): the same weights and rows.
    let b = tmp("teacher-b");
    let ckpt = a.join("checkpoints").join("batch-000002");
    assert_eq!(rows(&ckpt.join(TEACHER_CSV)).len(), 3);
    let sb = train(&cfg, &b, Some(&ckpt), &|_| {}).unwrap();
    assert_eq!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sb.weights).unwrap().params
    );
    assert_eq!(rows(&b.join(TEACHER_CSV)), rows_a);
    // Without a teacher the pull is off and the run writes no teacher.csv.
    let c = tmp("teacher-c");
    let plain = TrainConfig {
        episodes: 2,
        ..tiny()
    };
    train(&plain, &c, None, &|p| assert_eq!(p.update.teacher_kl, 0.0)).unwrap();
    assert!(!c.join(TEACHER_CSV).exists());
}

#[test]
fn teacher_configs_are_checked() {
    let err = |c: &TrainConfig| c.validate().unwrap_err().one_line();
    let mut c = tiny();
    c.teacher_coef = 1.0;
    assert!(err(&c).contains("needs `teacher`"), "{}", err(&c));
    c.teacher_coef = 0.0;
    c.teacher = Some("ppo-aa".into());
    assert!(err(&c).contains("unused"), "{}", err(&c));
    c.teacher_coef = -1.0;
    assert!(err(&c).contains("teacher_coef"), "{}", err(&c));
    // A mix entry's own coefficient counts as a pull and is range-checked.
    c.teacher_coef = 0.0;
    c.mix = vec![config::MixEntry {
        teacher_coef: Some(0.5),
        ..config::MixEntry::of("train")
    }];
    c.validate().unwrap();
    let s = setup(&c).unwrap();
    assert_eq!(s.episode(&c, 0, 1).unwrap().teacher_coef, 0.5);
    c.mix[0].teacher_coef = Some(f64::NAN);
    assert!(err(&c).contains("mix[0].teacher_coef"), "{}", err(&c));
    // An unknown teacher and a teacher with keys for an actor without them are errors that
    // name it.
    c.mix[0].teacher_coef = Some(0.5);
    c.teacher = Some("no-such-policy".into());
    let e = setup(&c).err().unwrap().one_line();
    assert!(e.contains("teacher `no-such-policy`"), "{e}");
    c.teacher = Some("ppo-aa".into());
    c.actor.variant = Variant::Ppo;
    let e = setup(&c).err().unwrap().one_line();
    assert!(
        e.contains("teacher `ppo-aa`") && e.contains("attention"),
        "{e}"
    );
}

#[test]
fn each_mix_entry_is_pulled_towards_its_own_teacher() {
    let file = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/weights/ppo-aa-checkpoint/actor.safetensors"
    );
    let entry = |teacher: Option<&str>| config::MixEntry {
        teacher: teacher.map(str::to_owned),
        teacher_coef: Some(5.0),
        ..config::MixEntry::of("train")
    };
    let with = |mix: Vec<config::MixEntry>, teacher: Option<&str>| TrainConfig {
        teacher: teacher.map(str::to_owned),
        mix,
        mix_draw: config::MixDraw::Stratified,
        lr: 2e-3,
        ..tiny()
    };
    // Entry 0 learns from the file, entry 1 from the shipped policy: two teachers, each
    // episode pulled by its entry's.
    let two = with(vec![entry(None), entry(Some("ppo-aa"))], Some(file));
    two.validate().unwrap();
    assert_eq!(two.teachers(), vec![file, "ppo-aa"]);
    let s = setup(&two).unwrap();
    assert_eq!(s.teachers.len(), 2);
    let of = |c: &TrainConfig, e: u64| setup(c).unwrap().episode(c, e, 1).unwrap().teacher;
    assert_eq!((of(&two, 0), of(&two, 1)), (0, 1));
    // An entry naming the config's teacher is pulled exactly as by the config's; a second
    // teacher changes what is learned.
    let one = with(vec![entry(None), entry(None)], Some(file));
    let named = with(vec![entry(Some(file)), entry(Some(file))], None);
    let weights = |c: &TrainConfig, name: &str| {
        let out = tmp(name);
        let s = train(c, &out, None, &|p| assert!(p.update.teacher_pulled > 0.0)).unwrap();
        assert!(out.join(TEACHER_CSV).exists());
        load_actor(&s.weights).unwrap().params
    };
    let w_one = weights(&one, "teachers-one");
    assert_eq!(weights(&named, "teachers-named"), w_one);
    assert_ne!(weights(&two, "teachers-two"), w_one);
    // An entry's teacher needs its pull; a config teacher every entry replaces is unused.
    let err = |c: &TrainConfig| c.validate().unwrap_err().one_line();
    let mut idle = with(vec![entry(None), entry(Some("ppo-aa"))], Some(file));
    idle.mix[1].teacher_coef = Some(0.0);
    let e = err(&idle);
    assert!(
        e.contains("mix[1].teacher = \"ppo-aa\" is unused: set mix[1].teacher_coef > 0"),
        "{e}"
    );
    let shadowed = with(vec![entry(Some("ppo-aa"))], Some(file));
    let e = err(&shadowed);
    assert!(
        e.contains("is unused") && e.contains("without its own teacher"),
        "{e}"
    );
    let mut unknown = with(vec![entry(Some("no-such-policy"))], None);
    unknown.validate().unwrap();
    unknown.mix[0].teacher = Some("no-such-policy".into());
    let e = setup(&unknown).err().unwrap().one_line();
    assert!(e.contains("teacher `no-such-policy`"), "{e}");
}

#[test]
fn a_demonstrator_teaches_its_actions_and_is_checked() {
    let cfg = TrainConfig {
        demonstrator: Some("olfati-saber".into()),
        demonstrator_coef: 5.0,
        lr: 2e-3,
        episodes: 40,
        ..tiny()
    };
    let a = tmp("demo-a");
    let sa = train(&cfg, &a, None, &|p| assert!(p.update.demo_pulled > 0.0)).unwrap();
    let rows_a = rows(&a.join(DEMONSTRATOR_CSV));
    assert_eq!(rows_a[0], DEMONSTRATOR_HEADER);
    assert_eq!(rows_a.len(), 21);
    // The cross-entropy to the demonstrator's actions falls (noisily: new states each batch).
    let ce = |r: &[String]| {
        r.iter()
            .map(|r| r.split(',').nth(1).unwrap().parse::<f64>().unwrap())
            .sum::<f64>()
            / r.len() as f64
    };
    let (first, last) = (ce(&rows_a[1..4]), ce(&rows_a[18..]));
    assert!(last < first - 0.3, "cross-entropy {first} -> {last}");
    // Resumes bit for bit.
    let b = tmp("demo-b");
    let ckpt = a.join("checkpoints").join("batch-000018");
    let sb = train(&cfg, &b, Some(&ckpt), &|_| {}).unwrap();
    assert_eq!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sb.weights).unwrap().params
    );
    assert_eq!(rows(&b.join(DEMONSTRATOR_CSV)), rows_a);
    // A smoothed target (actions commanding nearly the demonstrator's acceleration share its
    // mass) trains too, to other weights.
    let c = tmp("demo-c");
    let smooth = TrainConfig {
        demonstrator_sigma: 0.05,
        ..cfg.clone()
    };
    let sc = train(&smooth, &c, None, &|_| {}).unwrap();
    let rows_c = rows(&c.join(DEMONSTRATOR_CSV));
    let (first, last) = (ce(&rows_c[1..4]), ce(&rows_c[18..]));
    assert!(
        last < first - 0.1,
        "smoothed cross-entropy {first} -> {last}"
    );
    assert_ne!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sc.weights).unwrap().params
    );
    // Checked like the teacher; an unknown demonstrator is named.
    let err = |c: &TrainConfig| c.validate().unwrap_err().one_line();
    let mut c = tiny();
    c.demonstrator_coef = 1.0;
    assert!(err(&c).contains("needs `demonstrator`"), "{}", err(&c));
    c.demonstrator_coef = 0.0;
    c.demonstrator = Some("hpfc".into());
    assert!(
        err(&c).contains("demonstrator = \"hpfc\" is unused"),
        "{}",
        err(&c)
    );
    c.demonstrator = None;
    c.demonstrator_sigma = 0.05;
    assert!(err(&c).contains("demonstrator_sigma"), "{}", err(&c));
    c.demonstrator_sigma = 0.0;
    c.demonstrator_coef = 1.0;
    c.demonstrator = Some("no-such".into());
    let e = setup(&c).err().unwrap().one_line();
    assert!(e.contains("demonstrator `no-such`"), "{e}");
}

#[test]
fn a_mix_entry_asks_its_own_demonstrator_and_is_checked() {
    let entry = |demonstrator: Option<&str>, coef: Option<f64>| config::MixEntry {
        demonstrator_coef: coef,
        demonstrator: demonstrator.map(Into::into),
        ..config::MixEntry::of("train")
    };
    let mut cfg = TrainConfig {
        mix_draw: config::MixDraw::Stratified,
        mix: vec![entry(Some("olfati-saber"), Some(5.0)), entry(None, None)],
        ..tiny()
    };
    // Only the first entry's episodes ask, and they ask its demonstrator.
    let s = setup(&cfg).unwrap();
    for e in 0..6u64 {
        let spec = s.episode_of_run(&cfg, e).unwrap();
        let asked = (e % 2 == 0).then_some("olfati-saber");
        assert_eq!(spec.demonstrator.as_deref(), asked, "episode {e}");
        assert_eq!(spec.demo_coef, if e % 2 == 0 { 5.0 } else { 0.0 });
    }
    assert_eq!(cfg.demonstrators(), ["olfati-saber"]);
    let out = tmp("demo-entry");
    train(&cfg, &out, None, &|p| assert!(p.update.demo_pulled > 0.0)).unwrap();
    assert_eq!(
        rows(&out.join(DEMONSTRATOR_CSV)).len(),
        3,
        "header + 2 batches"
    );
    // The config's demonstrator serves the entries without their own.
    cfg.demonstrator = Some("hpfc".into());
    cfg.mix[1].demonstrator_coef = Some(1.0);
    let s = setup(&cfg).unwrap();
    assert_eq!(
        s.episode_of_run(&cfg, 1).unwrap().demonstrator.as_deref(),
        Some("hpfc")
    );
    assert_eq!(cfg.demonstrators(), ["olfati-saber", "hpfc"]);
    // Each name is asked by some entry, each asking entry has a name; unknown names are named.
    let err = |c: &TrainConfig| c.validate().unwrap_err().one_line();
    let mut c = cfg.clone();
    c.mix[1].demonstrator_coef = Some(0.0);
    assert!(
        err(&c).contains("demonstrator = \"hpfc\" is unused"),
        "{}",
        err(&c)
    );
    let mut c = cfg.clone();
    c.mix[0].demonstrator_coef = None;
    assert!(
        err(&c).contains("mix[0].demonstrator = \"olfati-saber\" is unused"),
        "{}",
        err(&c)
    );
    let mut c = cfg.clone();
    c.demonstrator = None;
    assert!(
        err(&c).contains("mix[1].demonstrator_coef > 0 needs `demonstrator`"),
        "{}",
        err(&c)
    );
    let mut c = cfg.clone();
    c.mix[0].demonstrator = Some("no-such".into());
    let e = setup(&c).err().unwrap().one_line();
    assert!(e.contains("demonstrator `no-such`"), "{e}");
    // A run's config.toml keeps the entries' own demonstrators.
    assert_eq!(
        TrainConfig::from_toml("config", &cfg.to_toml()).unwrap(),
        cfg
    );
}

#[test]
fn the_shield_labels_unsafe_actions_and_resumes_bit_identically() {
    let cfg = TrainConfig {
        scenario: "encounter".into(),
        robots: Some(5),
        obstacles: Some(8),
        steps: Some(60),
        shield_coef: 5.0,
        lr: 2e-3,
        episodes: 24,
        ..tiny()
    };
    let a = tmp("shield-a");
    let pulled = RefCell::new(0.0);
    let sa = train(&cfg, &a, None, &|p| {
        *pulled.borrow_mut() += p.update.shield_pulled
    })
    .unwrap();
    assert!(*pulled.borrow() > 0.0, "the encounters hold unsafe states");
    let rows_a = rows(&a.join(SHIELD_CSV));
    assert_eq!(rows_a[0], SHIELD_HEADER);
    assert_eq!(rows_a.len(), 13);
    // Samples the shield labels were pulled (the term's effect on a distribution is
    // `safety_loss`'s test); the weights differ from a run without it (below).
    let agreement: Vec<f64> = rows_a[1..]
        .iter()
        .map(|r| r.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert!(agreement.iter().all(|a| (0.0..=1.0).contains(a)));
    // Resumes bit for bit.
    let b = tmp("shield-b");
    let ckpt = a.join("checkpoints").join("batch-000011");
    let sb = train(&cfg, &b, Some(&ckpt), &|_| {}).unwrap();
    assert_eq!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sb.weights).unwrap().params
    );
    assert_eq!(rows(&b.join(SHIELD_CSV)), rows_a);
    // Without the term the run trains to other weights.
    let c = tmp("shield-c");
    let plain = TrainConfig {
        shield_coef: 0.0,
        ..cfg.clone()
    };
    let sc = train(&plain, &c, None, &|_| {}).unwrap();
    assert!(!c.join(SHIELD_CSV).exists());
    assert_ne!(
        load_actor(&sa.weights).unwrap().params,
        load_actor(&sc.weights).unwrap().params
    );
    // QMIX has no policy loss to add it to; a negative β_s is an error.
    for bad in [
        TrainConfig {
            shield_coef: 1.0,
            ..tiny_for(Algorithm::Qmix)
        },
        TrainConfig {
            shield_coef: -1.0,
            ..tiny()
        },
        TrainConfig {
            shield_coef: 1.0,
            shield_margin: 2.0,
            ..tiny()
        },
    ] {
        let e = setup(&bad).err().unwrap().one_line();
        assert!(e.contains("shield_"), "{e}");
    }
}

#[test]
fn a_mix_entry_asks_the_shield_for_its_own_margin() {
    use crate::shield::Clearance;
    let entry = |margin| config::MixEntry {
        robots: Some([5, 5]),
        obstacles: Some([8, 8]),
        shield_margin: margin,
        ..config::MixEntry::of("encounter")
    };
    let cfg = |margin| TrainConfig {
        steps: Some(40),
        shield_coef: 5.0,
        episodes: 2,
        mix: vec![entry(margin)],
        ..tiny()
    };
    let margin_of = |c: &TrainConfig| setup(c).unwrap().episode(c, 0, 1).unwrap().shield_clearance;
    assert_eq!(margin_of(&cfg(Some(0.4))), Clearance::uniform(0.4));
    assert_eq!(margin_of(&cfg(None)), Clearance::SHIELD);
    // The robots' clearance: the entry's, else the config's, else the entry's margin.
    let mut c = cfg(Some(0.4));
    c.shield_robot_margin = Some(0.1);
    let split = Clearance {
        obstacles: 0.4,
        robots: 0.1,
    };
    assert_eq!(margin_of(&c), split);
    c.shield_robot_margin = None;
    c.mix[0].shield_robot_margin = Some(0.1);
    assert_eq!(margin_of(&c), split);
    c.mix[0].shield_robot_margin = Some(-0.1);
    let e = setup(&c).err().unwrap().one_line();
    assert!(e.contains("mix[0].shield_robot_margin"), "{e}");
    // The labels are asked at the entry's margin: a wider one finds more actions unsafe.
    let pulled = |margin| {
        let out = tmp("entry-margin");
        let total = RefCell::new(0.0);
        train(&cfg(margin), &out, None, &|p| {
            *total.borrow_mut() += p.update.shield_pulled
        })
        .unwrap();
        total.into_inner()
    };
    assert!(pulled(Some(0.4)) > pulled(None));
    let e = setup(&cfg(Some(1.5))).err().unwrap().one_line();
    assert!(e.contains("mix[0].shield_margin"), "{e}");
}

/// `name` if it names a file in the repository (`policies/...`, also `FILE+shield`), made
/// absolute from the workspace root; a scenario's or policy's plain name as it is.
fn from_root(root: &Path, name: &str) -> String {
    if name.contains(".toml") || name.contains(".safetensors") {
        root.join(name).display().to_string()
    } else {
        name.to_owned()
    }
}

/// Every TOML file under `policies/recipes` is either a train config — whose mixture,
/// teacher and demonstrator load and whose first ten batches' worlds are drawn and built as
/// training draws them — or a scenario that loads. A recipe that names a moved file, or a
/// mixture entry whose first layouts cannot be placed, fails here rather than hours into a run.
#[test]
fn every_committed_recipe_loads_and_draws_its_worlds() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut files = Vec::new();
    let mut dirs = vec![root.join("policies/recipes")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "toml") {
                files.push(p);
            }
        }
    }
    files.sort();
    let (mut configs, mut scenarios) = (0, 0);
    for path in &files {
        let text = std::fs::read_to_string(path).unwrap();
        let name = path.display().to_string();
        let mut config = match TrainConfig::from_toml(&name, &text) {
            Ok(c) => c,
            Err(as_config) => {
                if let Err(as_scenario) = Scenario::load(&name) {
                    panic!(
                        "{name} is neither a train config ({}) nor a scenario ({as_scenario})",
                        as_config.one_line()
                    );
                }
                scenarios += 1;
                continue;
            }
        };
        config.scenario = from_root(root, &config.scenario);
        config.teacher = config.teacher.map(|t| from_root(root, &t));
        config.demonstrator = config.demonstrator.map(|d| from_root(root, &d));
        for entry in &mut config.mix {
            entry.scenario = from_root(root, &entry.scenario);
            entry.demonstrator = entry.demonstrator.take().map(|d| from_root(root, &d));
            entry.teacher = entry.teacher.take().map(|t| from_root(root, &t));
        }
        let s = setup(&config).unwrap_or_else(|e| panic!("{name}: {}", e.one_line()));
        let per_batch: u64 = s.mix.iter().map(|(_, m)| m.weight as u64).sum();
        for e in 0..10 * per_batch.max(config.episodes_per_batch as u64) {
            s.episode_of_run(&config, e)
                .unwrap_or_else(|err| panic!("{name}: episode {e}: {}", err.one_line()));
        }
        configs += 1;
    }
    assert!(
        configs >= 10 && scenarios >= 3,
        "{configs} configs, {scenarios} scenarios"
    );
}

#[test]
fn a_mix_entry_lays_its_params_over_the_scenario_like_a_copy_of_the_file_would() {
    // The copy: the built-in `train` with `[params.grf] c_t1 = 0.01` appended.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("train-tracking.toml");
    let text = std::fs::read_to_string(root.join("scenarios/train.toml")).unwrap();
    std::fs::write(&file, text + "\n[params.grf]\nc_t1 = 0.01\n").unwrap();
    let patch: toml::Table = "grf = { c_t1 = 0.01 }".parse().unwrap();
    let cfg = |entry: config::MixEntry| TrainConfig {
        steps: Some(20),
        episodes: 2,
        mix: vec![entry],
        ..tiny()
    };
    let over = cfg(config::MixEntry {
        params: Some(patch),
        ..config::MixEntry::of("train")
    });
    let copy = cfg(config::MixEntry::of(file.to_str().unwrap()));
    let (a, b) = (setup(&over).unwrap(), setup(&copy).unwrap());
    for e in 0..3u64 {
        let (wa, wb) = (
            a.episode(&over, e, 7).unwrap().world,
            b.episode(&copy, e, 7).unwrap().world,
        );
        assert_eq!(wa.params().grf.c_t1, 0.01);
        assert_eq!(wa.params(), wb.params());
        assert_eq!(wa.positions(), wb.positions(), "episode {e}: the same draw");
    }
    // The run's config.toml keeps the entry's params and reads back to the same config.
    let back = TrainConfig::from_toml("config.toml", &over.to_toml()).unwrap();
    assert_eq!(back, over);
    // An unknown key or a bad value names the entry and the field.
    for (text, field) in [
        ("grf = { c_t9 = 1.0 }", "c_t9"),
        ("physics = { dt = 0.0 }", "params.physics.dt"),
    ] {
        let bad = cfg(config::MixEntry {
            params: Some(text.parse().unwrap()),
            ..config::MixEntry::of("train")
        });
        let e = setup(&bad).err().unwrap().one_line();
        assert!(
            e.contains("[[mix]] entry `train`") && e.contains(field),
            "{e}"
        );
    }
    // Parameters that change the observation's scaling are refused as another scenario's are.
    let bad = TrainConfig {
        mix: vec![
            config::MixEntry::of("train"),
            config::MixEntry {
                params: Some("open = { d_o_max = 3.0 }".parse().unwrap()),
                ..config::MixEntry::of("train")
            },
        ],
        ..cfg(config::MixEntry::of("train"))
    };
    let e = setup(&bad).err().unwrap().one_line();
    assert!(e.contains("one observation scaling"), "{e}");
}
