//! QMIX's loss gradient, targets, schedule and replay buffer.
use crate::OneLine;

use super::*;
use crate::nn::testutil::{assert_grad_close, fd_grad};
use crate::nn::{ActorConfig, FeatureScales, Variant};
use crate::ppo::rollout::{collect, Behaviour, RewardMode};
use murmur_world::{Overrides, Scenario, WorldParams};

fn episode(robots: usize, steps: usize, actor: &ActorNet, params: &[f32], eps: f32) -> Episode {
    let mut s = Scenario::load("train").unwrap();
    s.apply(&Overrides {
        robots: Some(robots),
        obstacles: Some(4),
        steps: None,
    })
    .unwrap();
    let world = s.build(7).unwrap();
    let scales = FeatureScales::from_params(&WorldParams::default());
    collect(
        world,
        steps,
        actor,
        params,
        &scales,
        RewardMode::Global,
        Behaviour::EpsGreedy(eps),
        5,
        None,
        None,
    )
}

fn small(variant: Variant) -> (ActorNet, MixerNet) {
    let actor = ActorNet::new(&ActorConfig {
        variant,
        nbr_embed: 4,
        value_dim: 3,
        own_embed: 5,
        hidden: vec![6],
    })
    .unwrap();
    let mixer = MixerNet::new(&MixerConfig {
        state_embed: 3,
        embed: 4,
    })
    .unwrap();
    (actor, mixer)
}

fn check_td_gradient(variant: Variant) {
    let (actor, mixer) = small(variant);
    // Weights away from the near-uniform initialisation, so every path carries gradient
    // (the keys too: the episode is collected with them).
    let qp: Vec<f64> = crate::nn::testutil::rand_vec(actor.n_params(), 3)
        .iter()
        .map(|v| 0.5 * v)
        .collect();
    // Enough robots in the 15 m arena that some have several neighbours.
    let ep = episode(40, 6, &actor, &crate::nn::real::cast(&qp), 0.5);
    let mut tr = Transitions::default();
    // Two transitions, one of them the last step (its next frame is `last`).
    tr.push(&ep, 2, actor.uses_keys(), 0.01);
    tr.push(&ep, 5, actor.uses_keys(), 0.01);
    assert_eq!(tr.groups, vec![0, 40, 80]);
    assert_eq!(tr.next.len(), 80);
    assert!(tr.now.neighbors() > 0 && tr.next.neighbors() > 0);
    let tr: Transitions<f64> = tr.cast();
    let mp: Vec<f64> = crate::nn::testutil::rand_vec(mixer.n_params(), 4)
        .iter()
        .map(|v| 0.8 * v)
        .collect();
    let nets = Nets {
        actor: &actor,
        mixer: &mixer,
    };
    let y = vec![0.3, -0.2];
    let tau = 0.7;
    let loss = |q: &[f64], m: &[f64]| {
        let mut s = QScratch::default();
        let (mut gq, mut gm) = (vec![0.0; q.len()], vec![0.0; m.len()]);
        td_loss(nets, q, m, &tr, &y, tau, 2.0, &mut s, &mut gq, &mut gm).0
    };
    let mut s = QScratch::default();
    let (mut gq, mut gm) = (vec![0.0; qp.len()], vec![0.0; mp.len()]);
    td_loss(nets, &qp, &mp, &tr, &y, tau, 2.0, &mut s, &mut gq, &mut gm);
    let fq = fd_grad(&qp, |q| loss(q, &mp));
    for spec in actor.layout.specs() {
        let r = spec.range();
        assert_grad_close(
            &format!("{} TD loss wrt agent {}", variant.name(), spec.name),
            &gq[r.clone()],
            &fq[r],
        );
    }
    assert_grad_close("TD loss wrt mixer", &gm, &fd_grad(&mp, |m| loss(&qp, m)));
}

#[test]
fn qmix_td_loss_gradient_matches_finite_differences_through_the_aa_network() {
    check_td_gradient(Variant::PpoAa);
}

#[test]
fn qmix_td_loss_gradient_matches_finite_differences_without_keys() {
    check_td_gradient(Variant::Ppo);
}

#[test]
fn targets_bootstrap_from_the_next_step_with_the_team_reward() {
    let (actor, mixer) = small(Variant::PpoAa);
    let qp = actor.init(2);
    let mp = mixer.init(3);
    let ep = episode(3, 4, &actor, &qp, 0.2);
    let mut tr = Transitions::default();
    tr.push(&ep, 1, true, 0.5);
    let mean: f32 = ep.rewards[3..6].iter().sum::<f32>() / 3.0;
    assert!((tr.rewards[0] - 0.5 * mean).abs() < 1e-6);
    // The next frame is step 2's observation.
    assert_eq!(
        &tr.next.own[..],
        &ep.own[2 * 3 * crate::nn::N_OWN..3 * 3 * crate::nn::N_OWN]
    );
    let nets = Nets {
        actor: &actor,
        mixer: &mixer,
    };
    let mut s = QScratch::default();
    // With the target networks equal to the online ones, Double Q changes nothing.
    let a = targets(nets, &qp, &qp, &mp, &tr, 0.9, 1.0, true, &mut s);
    let b = targets(nets, &qp, &qp, &mp, &tr, 0.9, 1.0, false, &mut s);
    assert_eq!(a, b);
    // γ = 0: the target is the reward.
    let c = targets(nets, &qp, &qp, &mp, &tr, 0.0, 1.0, true, &mut s);
    assert_eq!(c, tr.rewards);
}

#[test]
fn epsilon_falls_linearly_then_stays() {
    let c = QmixConfig {
        epsilon_start: 1.0,
        epsilon_end: 0.1,
        epsilon_anneal_steps: 1000,
        ..Default::default()
    };
    assert_eq!(c.epsilon(0), 1.0);
    assert!((c.epsilon(500) - 0.55).abs() < 1e-6);
    assert!((c.epsilon(1000) - 0.1).abs() < 1e-6);
    assert!((c.epsilon(10_000) - 0.1).abs() < 1e-6);
}

#[test]
fn the_replay_buffer_keeps_the_newest_episodes_and_round_trips_exactly() {
    let (actor, _) = small(Variant::PpoAa);
    let p = actor.init(4);
    let mut r = Replay::new(2);
    let eps: Vec<Episode> = (0..3).map(|k| episode(3 + k, 5, &actor, &p, 0.3)).collect();
    for e in &eps {
        r.push(e);
    }
    assert_eq!(r.episodes.len(), 2);
    assert_eq!(r.episodes[0].robots, 4);
    assert_eq!(r.transitions(), 10);
    assert_eq!(r.locate(7), (1, 2));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.bin");
    r.save(&path).unwrap();
    assert_eq!(Replay::load(&path).unwrap(), r);
    // Any damage is an error that names the file, never a panic.
    let bytes = std::fs::read(&path).unwrap();
    for k in [0, 9, 20, bytes.len() / 2, bytes.len() - 1] {
        let mut b = bytes.clone();
        b[k] ^= 0x40;
        std::fs::write(&path, &b).unwrap();
        let e = Replay::load(&path).unwrap_err().one_line();
        assert!(e.contains("replay.bin"), "{e}");
    }
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    assert!(Replay::load(&path).is_err());
}
