//! The PPO losses of §IV-D, with their gradients.
//!
//! Policy (to be minimised, the negated surrogate objective L_a = E[L_cl + c_e S[π]]):
//!
//!   L_π = -(1/N) Σ_b w_b [ min(ρ_b Â_b, clip(ρ_b, 1-ε, 1+ε) Â_b) + c_e S_b ],
//!   ρ_b = exp(log π(a_b|o_b) - log π_old(a_b|o_b)),  S_b = -Σ_k π_k log π_k,
//!
//! with w_b = 0 for robots that were stopped (their command had no effect) and N the number of
//! active samples of the whole minibatch (so that minibatch shards add up). Gradient wrt
//! log π_b: -(w_b/N) ρ_b Â_b at the taken action when the unclipped term is the minimum,
//! plus the entropy part (w_b/N) c_e π_k (log π_k + 1) for every k.
//!
//! Teacher (kickstarting, Schmitt et al. 2018; added to L_π when a teacher is configured):
//!
//!   L_T = (1/N) Σ_b β_b w_b KL(π_T,b ‖ π_b) = (1/N) Σ_b β_b w_b Σ_k π_T,k (log π_T,k - log π_k),
//!
//! gradient wrt log π_b,k: -(β_b w_b/N) π_T,k (the teacher is a constant).
//!
//! Demonstrator (behaviour cloning on the learner's states, DAgger-style labels), the
//! cross-entropy to a target distribution p_b (one-hot on the demonstrator's action, or
//! smoothed over actions that command similar accelerations):
//!
//!   L_D = (1/N) Σ_b β_b w_b (−Σ_k p_b,k log π_b,k),  gradient wrt log π_b,k: −β_b w_b p_b,k/N.
//!
//! Shield (the safe set S_b of the shield's check, [`crate::shield::SafetyCheck`]):
//!
//!   L_S = (1/N) Σ_b β_b w_b (−log Σ_{k∈S_b} π_b,k),
//!
//! gradient wrt log π_b,k: −(β_b w_b/N) π_b,k / M_b for k ∈ S_b (M_b = Σ_{k∈S_b} π_b,k), 0
//! elsewhere — through the log-softmax, the cross-entropy gradient towards π restricted to S_b
//! and renormalised: unsafe actions lose their mass, the safe ones keep their ratios.
//!
//! Value (critic, L_c = E[(G - V)²] on normalised returns):
//!
//!   L_V = (1/B) Σ_b ½ (V_b - G_b)²,   dL_V/dV_b = (V_b - G_b) / B.

use crate::nn::Real;
use crate::shield::ActionSet;
use murmur_world::N_ACTIONS;

/// Per-sample inputs of the policy loss.
#[derive(Clone, Copy, Debug)]
pub struct PolicyTarget<T> {
    pub action: usize,
    pub old_logp: T,
    pub advantage: T,
    /// 1 for an active robot, 0 for a stopped one.
    pub weight: T,
}

/// Sums over the samples of one call (divide by the count for means).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PolicyStats {
    pub loss: f64,
    pub entropy: f64,
    /// Σ (ρ - 1) - ln ρ, an unbiased, non-negative estimator of KL(π_old ‖ π).
    pub approx_kl: f64,
    /// Number of samples whose ratio was outside [1-ε, 1+ε].
    pub clipped: f64,
    /// Number of active samples.
    pub active: f64,
}

impl PolicyStats {
    pub fn add(&mut self, o: &PolicyStats) {
        self.loss += o.loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clipped += o.clipped;
        self.active += o.active;
    }
}

/// L_π and dL_π/dlogπ (B × 130, into `dlogp`) for log-probabilities `logp` (B × 130).
/// `norm` is N, the active-sample count of the whole minibatch.
pub fn policy_loss<T: Real>(
    logp: &[T],
    targets: &[PolicyTarget<T>],
    clip: f64,
    entropy_coef: f64,
    norm: f64,
    dlogp: &mut Vec<T>,
) -> PolicyStats {
    dlogp.clear();
    dlogp.resize(logp.len(), T::ZERO);
    let mut st = PolicyStats::default();
    let inv_n = 1.0 / norm.max(1.0);
    let ce = T::from_f64(entropy_coef);
    for ((lp, d), t) in logp
        .chunks_exact(N_ACTIONS)
        .zip(dlogp.chunks_exact_mut(N_ACTIONS))
        .zip(targets)
    {
        let w = t.weight.to_f64();
        if w == 0.0 {
            continue;
        }
        let scale = w * inv_n;
        let log_ratio = (lp[t.action] - t.old_logp).to_f64();
        let ratio = log_ratio.exp();
        let adv = t.advantage.to_f64();
        let unclipped = ratio * adv;
        let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
        let surrogate = unclipped.min(clipped);
        let mut entropy = 0.0;
        for (dk, &l) in d.iter_mut().zip(lp) {
            let pk = l.exp();
            entropy -= (pk * l).to_f64();
            *dk = T::from_f64(scale) * ce * pk * (l + T::ONE);
        }
        if unclipped <= clipped {
            d[t.action] -= T::from_f64(scale * unclipped);
        }
        st.loss -= scale * (surrogate + entropy_coef * entropy);
        st.entropy += w * entropy;
        st.approx_kl += w * ((ratio - 1.0) - log_ratio);
        st.clipped += w * f64::from(u8::from((ratio - 1.0).abs() > clip));
        st.active += w;
    }
    st
}

/// What a sample is pulled towards: its teacher's log-probabilities, or a target distribution
/// (the demonstrator's).
#[derive(Clone, Copy, Debug)]
pub enum Target<'a, T> {
    LogProbs(&'a [T]),
    Probs(&'a [T]),
}

/// Sums of one call's pull towards targets.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TargetStats {
    /// Σ β_b w_b L_b / N (the term's share of the loss), L_b the KL for a [`Target::LogProbs`]
    /// and the cross-entropy for a [`Target::Probs`] (they differ by the target's entropy, a
    /// constant).
    pub loss: f64,
    /// Σ L_b over the pulled samples (β_b w_b > 0).
    pub sum: f64,
    /// Pulled samples whose most probable action is their label (with labels).
    pub agree: f64,
    /// Number of pulled samples.
    pub pulled: f64,
}

impl TargetStats {
    pub fn add(&mut self, o: &TargetStats) {
        self.loss += o.loss;
        self.sum += o.sum;
        self.agree += o.agree;
        self.pulled += o.pulled;
    }
}

/// Add the gradient of L_T (teacher) or L_D (demonstrator) to `dlogp` (B × 130) for the
/// student's `logp` and the `target` rows (B × 130); `pull` is β_b w_b per sample, `norm` N as
/// in [`policy_loss`]; `labels` (one action per sample) count the agreement.
pub fn target_loss<T: Real>(
    logp: &[T],
    target: Target<T>,
    labels: Option<&[u8]>,
    pull: &[T],
    norm: f64,
    dlogp: &mut [T],
) -> TargetStats {
    let mut st = TargetStats::default();
    let inv_n = 1.0 / norm.max(1.0);
    let (rows, log) = match target {
        Target::LogProbs(t) => (t, true),
        Target::Probs(p) => (p, false),
    };
    for (b_idx, (((lp, t), d), &b)) in logp
        .chunks_exact(N_ACTIONS)
        .zip(rows.chunks_exact(N_ACTIONS))
        .zip(dlogp.chunks_exact_mut(N_ACTIONS))
        .zip(pull)
        .enumerate()
    {
        let b = b.to_f64();
        if b == 0.0 {
            continue;
        }
        let scale = T::from_f64(b * inv_n);
        let mut l_b = 0.0;
        for ((dk, &l), &t) in d.iter_mut().zip(lp).zip(t) {
            let pk = if log { t.exp() } else { t };
            l_b += if log {
                (pk * (t - l)).to_f64()
            } else {
                -(pk * l).to_f64()
            };
            *dk -= scale * pk;
        }
        st.loss += b * inv_n * l_b;
        st.sum += l_b;
        if let Some(labels) = labels {
            let hit = crate::learned::argmax(lp) == labels[b_idx] as usize;
            st.agree += f64::from(u8::from(hit));
        }
        st.pulled += 1.0;
    }
    st
}

/// Add the gradient of L_S to `dlogp` for `logp` (B × 130) and the samples' `safe` sets;
/// `pull` is β_b w_b per sample (a sample with an empty set has nothing to move towards and
/// must not be pulled), `norm` N as in [`policy_loss`]. The stats' `sum` is Σ −log M_b and
/// `agree` counts the pulled samples whose most probable action is safe.
pub fn safety_loss<T: Real>(
    logp: &[T],
    safe: &[ActionSet],
    pull: &[T],
    norm: f64,
    dlogp: &mut [T],
) -> TargetStats {
    let mut st = TargetStats::default();
    let inv_n = 1.0 / norm.max(1.0);
    for (((lp, d), &b), &set) in logp
        .chunks_exact(N_ACTIONS)
        .zip(dlogp.chunks_exact_mut(N_ACTIONS))
        .zip(pull)
        .zip(safe)
    {
        let b = b.to_f64();
        if b == 0.0 {
            continue;
        }
        debug_assert!(!set.is_empty(), "a pulled sample has a safe action");
        let mass: f64 = (0..N_ACTIONS)
            .filter(|&k| set.contains(k))
            .map(|k| lp[k].to_f64().exp())
            .sum();
        let l_b = -mass.max(f64::MIN_POSITIVE).ln();
        let scale = b * inv_n / mass.max(f64::MIN_POSITIVE);
        for k in (0..N_ACTIONS).filter(|&k| set.contains(k)) {
            d[k] -= T::from_f64(scale * lp[k].to_f64().exp());
        }
        st.loss += b * inv_n * l_b;
        st.sum += l_b;
        st.agree += f64::from(u8::from(set.contains(crate::learned::argmax(lp))));
        st.pulled += 1.0;
    }
    st
}

/// L_V (returned, summed then divided by `norm` = B of the whole minibatch) and dL_V/dV.
pub fn value_loss<T: Real>(values: &[T], returns: &[T], norm: f64, dv: &mut Vec<T>) -> f64 {
    dv.clear();
    let inv = 1.0 / norm.max(1.0);
    let mut loss = 0.0;
    for (&v, &g) in values.iter().zip(returns) {
        let e = (v - g).to_f64();
        loss += 0.5 * e * e * inv;
        dv.push(T::from_f64(e * inv));
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::softmax::log_softmax_rows;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    /// `b` rows of random logits in (−2, 2) and their log-softmax.
    fn logits(b: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let z: Vec<f64> = rand_vec(b * N_ACTIONS, seed)
            .iter()
            .map(|v| 2.0 * v)
            .collect();
        let mut lp = vec![0.0; z.len()];
        log_softmax_rows(&z, N_ACTIONS, &mut lp);
        (z, lp)
    }

    #[test]
    fn clipped_surrogate_by_hand() {
        // Uniform policy; old log-prob makes ρ = 1.5 with Â = 2 (clipped at 1.2) and ρ = 0.5
        // with Â = 2 (unclipped, the minimum).
        let lp = vec![-(N_ACTIONS as f64).ln(); 2 * N_ACTIONS];
        let t = [
            PolicyTarget {
                action: 3,
                old_logp: lp[0] - 1.5f64.ln(),
                advantage: 2.0,
                weight: 1.0,
            },
            PolicyTarget {
                action: 4,
                old_logp: lp[0] - 0.5f64.ln(),
                advantage: 2.0,
                weight: 1.0,
            },
        ];
        let mut d = Vec::new();
        let st = policy_loss(&lp, &t, 0.2, 0.0, 2.0, &mut d);
        assert!((st.loss - -(1.2 * 2.0 + 0.5 * 2.0) / 2.0).abs() < 1e-12);
        assert_eq!(st.clipped, 2.0);
        // The clipped sample has no gradient; the other -ρÂ/N at its action.
        assert_eq!(d[3], 0.0);
        assert!((d[N_ACTIONS + 4] - -0.5).abs() < 1e-12);
        assert!((st.entropy - 2.0 * (N_ACTIONS as f64).ln()).abs() < 1e-9);
    }

    #[test]
    fn stopped_robots_do_not_count() {
        let lp = vec![-(N_ACTIONS as f64).ln(); N_ACTIONS];
        let t = [PolicyTarget {
            action: 0,
            old_logp: 0.0,
            advantage: 5.0,
            weight: 0.0,
        }];
        let mut d = Vec::new();
        let st = policy_loss(&lp, &t, 0.2, 0.01, 1.0, &mut d);
        assert_eq!(st, PolicyStats::default());
        assert!(d.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn teacher_term_is_zero_at_the_teacher_and_pulls_towards_it() {
        let z: Vec<f64> = rand_vec(2 * N_ACTIONS, 7).iter().map(|v| 3.0 * v).collect();
        let mut lp = vec![0.0; z.len()];
        log_softmax_rows(&z, N_ACTIONS, &mut lp);
        let mut d = vec![0.0; lp.len()];
        // The student is its own teacher: no loss; sample 1 is not pulled at all.
        let st = target_loss(&lp, Target::LogProbs(&lp), None, &[1.0, 0.0], 2.0, &mut d);
        assert!(st.loss.abs() < 1e-12 && st.sum.abs() < 1e-12, "{st:?}");
        assert_eq!(st.pulled, 1.0);
        assert!(d[N_ACTIONS..].iter().all(|&v| v == 0.0));
        // Against a uniform teacher the KL is positive and one gradient step lowers it.
        let uniform = vec![-(N_ACTIONS as f64).ln(); lp.len()];
        let mut d = vec![0.0; lp.len()];
        let st = target_loss(
            &lp,
            Target::LogProbs(&uniform),
            None,
            &[1.0, 1.0],
            2.0,
            &mut d,
        );
        assert!(st.sum > 0.1, "{st:?}");
        // Through the log-softmax: dL/dz_k = d_k - π_k Σ_j d_j.
        let mut zs = z.clone();
        for ((zr, dr), lr) in zs
            .chunks_exact_mut(N_ACTIONS)
            .zip(d.chunks_exact(N_ACTIONS))
            .zip(lp.chunks_exact(N_ACTIONS))
        {
            let sum: f64 = dr.iter().sum();
            for ((zk, &dk), &lk) in zr.iter_mut().zip(dr).zip(lr) {
                *zk -= 5.0 * (dk - lk.exp() * sum);
            }
        }
        let mut lq = vec![0.0; zs.len()];
        log_softmax_rows(&zs, N_ACTIONS, &mut lq);
        let mut d2 = vec![0.0; lp.len()];
        assert!(
            target_loss(
                &lq,
                Target::LogProbs(&uniform),
                None,
                &[1.0, 1.0],
                2.0,
                &mut d2
            )
            .sum < st.sum
        );
    }

    #[test]
    fn teacher_loss_gradient_matches_finite_differences() {
        let b = 3;
        let (_, lp) = logits(b, 51);
        let (_, lt) = logits(b, 52);
        let pull = [0.7, 0.0, 1.9];
        let f = |q: &[f64]| {
            let mut d = vec![0.0; q.len()];
            target_loss(q, Target::LogProbs(&lt), None, &pull, b as f64, &mut d).loss
        };
        let mut d = vec![0.0; lp.len()];
        target_loss(&lp, Target::LogProbs(&lt), None, &pull, b as f64, &mut d);
        assert_grad_close("teacher loss dlogp", &d, &fd_grad(&lp, f));
    }

    #[test]
    fn demo_loss_gradient_matches_finite_differences_and_counts_agreement() {
        let b = 3;
        let (_, lp) = logits(b, 61);
        let top = crate::learned::argmax(&lp[..N_ACTIONS]) as u8;
        let demo = [top, 7, 129];
        let pull = [1.5, 0.0, 0.4];
        // One-hot targets for samples 0 and 1, a smoothed one for sample 2.
        let mut target = vec![0.0; b * N_ACTIONS];
        target[top as usize] = 1.0;
        target[N_ACTIONS + 7] = 1.0;
        target[2 * N_ACTIONS + 129] = 0.75;
        target[2 * N_ACTIONS + 128] = 0.25;
        let f = |q: &[f64]| {
            let mut d = vec![0.0; q.len()];
            target_loss(
                q,
                Target::Probs(&target),
                Some(&demo),
                &pull,
                b as f64,
                &mut d,
            )
            .loss
        };
        let mut d = vec![0.0; lp.len()];
        let st = target_loss(
            &lp,
            Target::Probs(&target),
            Some(&demo),
            &pull,
            b as f64,
            &mut d,
        );
        assert_grad_close("demo loss dlogp", &d, &fd_grad(&lp, f));
        assert_eq!((st.pulled, st.agree), (2.0, 1.0));
        let ce2 = -0.75 * lp[2 * N_ACTIONS + 129] - 0.25 * lp[2 * N_ACTIONS + 128];
        assert!((st.sum + lp[top as usize] - ce2).abs() < 1e-12);
    }

    #[test]
    fn safety_loss_gradient_matches_finite_differences_and_moves_mass_to_the_safe_set() {
        let b = 3;
        let (z, lp) = logits(b, 71);
        let top = crate::learned::argmax(&lp[..N_ACTIONS]);
        // Sample 0: its favourite action is unsafe; sample 1 not pulled; sample 2: two safe.
        let mut s0 = ActionSet::default();
        (0..N_ACTIONS)
            .filter(|&k| k != top)
            .for_each(|k| s0.insert(k));
        assert_eq!(s0.len(), N_ACTIONS - 1);
        let mut s2 = ActionSet::default();
        s2.insert(5);
        s2.insert(129);
        let safe = [s0, ActionSet::ALL, s2];
        let pull = [1.2, 0.0, 0.5];
        let f = |q: &[f64]| {
            let mut d = vec![0.0; q.len()];
            safety_loss(q, &safe, &pull, b as f64, &mut d).loss
        };
        let mut d = vec![0.0; lp.len()];
        let st = safety_loss(&lp, &safe, &pull, b as f64, &mut d);
        assert_grad_close("safety loss dlogp", &d, &fd_grad(&lp, f));
        assert_eq!((st.pulled, st.agree), (2.0, 0.0));
        let m2 = lp[2 * N_ACTIONS + 5].exp() + lp[2 * N_ACTIONS + 129].exp();
        let m0 = 1.0 - lp[top].exp();
        assert!((st.sum - (-m0.ln() - m2.ln())).abs() < 1e-9);
        // A step along −gradient through the softmax raises the safe mass.
        let mut z2 = z.clone();
        for row in 0..b {
            let r = row * N_ACTIONS..(row + 1) * N_ACTIONS;
            let sum_d: f64 = d[r.clone()].iter().sum();
            for k in r {
                // dL/dz_k = dL/dl_k − π_k Σ_j dL/dl_j.
                z2[k] -= 5.0 * (d[k] - lp[k].exp() * sum_d);
            }
        }
        let mut lp2 = vec![0.0; z.len()];
        log_softmax_rows(&z2, N_ACTIONS, &mut lp2);
        assert!(1.0 - lp2[top].exp() > m0);
        assert!(lp2[2 * N_ACTIONS + 5].exp() + lp2[2 * N_ACTIONS + 129].exp() > m2);
        assert_eq!(
            &lp2[N_ACTIONS..2 * N_ACTIONS],
            &lp[N_ACTIONS..2 * N_ACTIONS]
        );
    }

    #[test]
    fn policy_loss_gradient_matches_finite_differences() {
        let b = 4;
        let (_, lp) = logits(b, 41);
        let noise = rand_vec(b, 42);
        let t: Vec<PolicyTarget<f64>> = (0..b)
            .map(|i| {
                let a = (i * 37) % N_ACTIONS;
                PolicyTarget {
                    action: a,
                    // log-ratios in ±0.4: both clipped and unclipped samples.
                    old_logp: lp[i * N_ACTIONS + a] - 0.4 * noise[i],
                    advantage: if i % 2 == 0 { 1.3 } else { -0.7 },
                    weight: 1.0,
                }
            })
            .collect();
        let f = |q: &[f64]| {
            let mut d = Vec::new();
            policy_loss(q, &t, 0.2, 0.05, b as f64, &mut d).loss
        };
        let mut d = Vec::new();
        policy_loss(&lp, &t, 0.2, 0.05, b as f64, &mut d);
        assert_grad_close("policy loss dlogp", &d, &fd_grad(&lp, f));
    }
}
