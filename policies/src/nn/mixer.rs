//! QMIX's monotonic mixing network (Rashid et al. 2018) for a variable number of robots.
//!
//! QMIX mixes the chosen-action values Q_i of the n agents of one step into Q_tot with a
//! network whose weights are produced from the global state s by hypernetworks and made
//! non-negative (absolute value), so that ∂Q_tot/∂Q_i ≥ 0 and each agent's greedy action
//! maximises Q_tot. The original's first hypernetwork emits an n × E matrix, which fixes n;
//! here n is 10–50 per episode, so each agent's row of that matrix is produced from the
//! agent's own state embedding next to the pooled global state, and the agents' terms are
//! averaged (the 1/n keeps Q_tot's scale independent of the flock size):
//!
//! ```text
//!   g_i    = ReLU(W_g x_i + b_g)                 x_i: robot i's own features   state_embed w
//!   G      = [mean_i g_i, max_i g_i]             the global state (SetPool)    2w
//!   W1_i   = | W_h1 [g_i, G] + b_h1 |            agent i's first-layer weights  E
//!   b1     = W_b1 G + b_b1                                                      E
//!   h      = ELU( (1/n) Σ_i Q_i W1_i + b1 )                                     E
//!   w2     = | W_h2 G + b_h2 |                                                  E
//!   V      = W_v2 ReLU(W_v1 G + b_v1) + b_v2     (state-dependent bias)          1
//!   Q_tot  = w2 · h + V
//! ```
//!
//! Monotone: W1_i ≥ 0, w2 ≥ 0 and ELU is increasing. Permutation-invariant in the agents.
//! The global state is every robot's own features (offset from the target, velocity,
//! target velocity, `stopped`, LiDAR sectors, other-flock slots), as the centralized critic
//! reads it ([`super::set`]).
//!
//! Backward, given dL/dQ_tot per group: through V, w2 (sign of its pre-activation), ELU
//! (derivative 1 above 0, e^x below), b1, and per agent dL/dQ_i = (1/n) dL/dpre_h · W1_i and
//! dL/dW1_i = (1/n) Q_i dL/dpre_h, then the hypernetworks and the set encoder.

use super::features::N_OWN;
use super::linear::Linear;
use super::mlp::{Mlp, MlpCache};
use super::net::{concat_cols, split_cols, MAX_WIDTH};
use super::param::ParamLayout;
use super::real::{resize, Real};
use super::set::{SetPool, SetPoolCache};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Mixer sizes (ours; QMIX's embed 32 is pymarl's default).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MixerConfig {
    /// Width w of the state encoder's g_i (G has 2w).
    pub state_embed: usize,
    /// Width E of the mixing layer.
    pub embed: usize,
}

impl Default for MixerConfig {
    fn default() -> Self {
        Self {
            state_embed: 64,
            embed: 32,
        }
    }
}

impl MixerConfig {
    pub fn validate(&self) -> Result<(), crate::Error> {
        for (name, v) in [
            ("qmix.mixer.state_embed", self.state_embed),
            ("qmix.mixer.embed", self.embed),
        ] {
            if v == 0 || v > MAX_WIDTH {
                return Err(crate::error::invalid!(
                    "{name} must be in 1..={MAX_WIDTH}, got {v}"
                ));
            }
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MixerNet {
    pub cfg: MixerConfig,
    pub layout: ParamLayout,
    pub state: SetPool,
    pub hyper_w1: Linear,
    pub hyper_b1: Linear,
    pub hyper_w2: Linear,
    pub v: Mlp,
}

/// Forward intermediates and backward scratch.
#[derive(Clone, Debug, Default)]
pub struct MixerCache<T> {
    pub set: SetPoolCache<T>,
    /// Per agent [g_i, G], rows × 3w.
    hin: Vec<T>,
    /// Per agent pre-|·| and |·| of W1_i, rows × E.
    pre1: Vec<T>,
    w1: Vec<T>,
    /// Per group.
    b1: Vec<T>,
    pre_h: Vec<T>,
    h: Vec<T>,
    pre2: Vec<T>,
    w2: Vec<T>,
    v: MlpCache<T>,
    /// Q_tot per group.
    pub q_tot: Vec<T>,
    dpre_h: Vec<T>,
    dpre2: Vec<T>,
    dpre1: Vec<T>,
    dv: Vec<T>,
    dg_v: Vec<T>,
    dg_w2: Vec<T>,
    dg_b1: Vec<T>,
    dhin: Vec<T>,
    dg_rows: Vec<T>,
    dpooled: Vec<T>,
}

fn elu<T: Real>(x: T) -> T {
    if x > T::ZERO {
        x
    } else {
        x.exp() - T::ONE
    }
}

/// d|x|/dx (0 at 0).
fn sign<T: Real>(x: T) -> T {
    if x > T::ZERO {
        T::ONE
    } else if x < T::ZERO {
        -T::ONE
    } else {
        T::ZERO
    }
}

fn abs<T: Real>(x: T) -> T {
    x.max(-x)
}

impl MixerNet {
    pub fn new(cfg: &MixerConfig) -> Result<Self, crate::Error> {
        cfg.validate()?;
        let (w, e) = (cfg.state_embed, cfg.embed);
        let mut layout = ParamLayout::default();
        let state = SetPool::new(&mut layout, "state_embed", N_OWN, w);
        let hyper_w1 = Linear::new(&mut layout, "hyper_w1", 3 * w, e);
        let hyper_b1 = Linear::new(&mut layout, "hyper_b1", 2 * w, e);
        let hyper_w2 = Linear::new(&mut layout, "hyper_w2", 2 * w, e);
        let v = Mlp::new(&mut layout, "v", 2 * w, &[e], 1);
        Ok(Self {
            cfg: cfg.clone(),
            layout,
            state,
            hyper_w1,
            hyper_b1,
            hyper_w2,
            v,
        })
    }

    pub fn n_params(&self) -> usize {
        self.layout.len()
    }

    /// PyTorch-default uniform initialisation from `seed`.
    pub fn init(&self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = self.layout.zeros();
        self.state.init(&mut p, &mut rng);
        for l in [&self.hyper_w1, &self.hyper_b1, &self.hyper_w2] {
            l.init(&mut p, 1.0, &mut rng);
        }
        self.v.init(&mut p, 1.0, &mut rng);
        p
    }

    /// Q_tot (into `c.q_tot`, one per group) of the agents' values `q` (one per row) with
    /// their own features `x` (rows × [`N_OWN`]); group k is rows `offsets[k]..offsets[k+1]`.
    pub fn forward<T: Real>(
        &self,
        p: &[T],
        q: &[T],
        x: &[T],
        offsets: &[u32],
        c: &mut MixerCache<T>,
    ) {
        let rows = *offsets.last().expect("offsets has groups + 1 entries") as usize;
        let groups = offsets.len() - 1;
        debug_assert_eq!(q.len(), rows);
        let (w, e) = (self.cfg.state_embed, self.cfg.embed);
        self.state.forward(p, x, offsets, &mut c.set);
        // [g_i, G] per agent.
        let mut gr = Vec::with_capacity(rows * 2 * w);
        for (k, o) in offsets.windows(2).enumerate() {
            for _ in o[0]..o[1] {
                gr.extend_from_slice(&c.set.pooled[k * 2 * w..(k + 1) * 2 * w]);
            }
        }
        concat_cols(&[(&c.set.g, w), (&gr, 2 * w)], rows, &mut c.hin);
        self.hyper_w1.forward(p, &c.hin, rows, &mut c.pre1);
        c.w1.clear();
        c.w1.extend(c.pre1.iter().map(|&v| abs(v)));
        let pooled = &c.set.pooled;
        self.hyper_b1.forward(p, pooled, groups, &mut c.b1);
        c.pre_h.clear();
        c.pre_h.extend_from_slice(&c.b1);
        for (k, o) in offsets.windows(2).enumerate() {
            let (a, z) = (o[0] as usize, o[1] as usize);
            if a == z {
                continue;
            }
            let inv = T::ONE / T::from_f64((z - a) as f64);
            let ph = &mut c.pre_h[k * e..(k + 1) * e];
            for (&qi, w1) in q[a..z].iter().zip(c.w1[a * e..z * e].chunks_exact(e)) {
                let qi = qi * inv;
                for (h, &wv) in ph.iter_mut().zip(w1) {
                    *h += qi * wv;
                }
            }
        }
        c.h.clear();
        c.h.extend(c.pre_h.iter().map(|&v| elu(v)));
        self.hyper_w2.forward(p, pooled, groups, &mut c.pre2);
        c.w2.clear();
        c.w2.extend(c.pre2.iter().map(|&v| abs(v)));
        self.v.forward(p, pooled, groups, &mut c.v);
        c.q_tot.clear();
        for k in 0..groups {
            let hw: T = c.h[k * e..(k + 1) * e]
                .iter()
                .zip(&c.w2[k * e..(k + 1) * e])
                .map(|(&a, &b)| a * b)
                .sum();
            c.q_tot.push(hw + c.v.output()[k]);
        }
    }

    /// Accumulate dL/dθ into `g` and write dL/dQ_i into `dq` (one per row), given dL/dQ_tot
    /// per group, after [`Self::forward`].
    #[allow(clippy::too_many_arguments)]
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        q: &[T],
        x: &[T],
        offsets: &[u32],
        c: &mut MixerCache<T>,
        dq_tot: &[T],
        g: &mut [T],
        dq: &mut Vec<T>,
    ) {
        let rows = *offsets.last().expect("offsets has groups + 1 entries") as usize;
        let groups = offsets.len() - 1;
        let (w, e) = (self.cfg.state_embed, self.cfg.embed);
        let pooled = &c.set.pooled;
        // V.
        c.dv.clear();
        c.dv.extend_from_slice(dq_tot);
        self.v
            .backward(p, pooled, groups, &mut c.v, &c.dv, g, Some(&mut c.dg_v));
        // w2 = |pre2| and h.
        c.dpre2.clear();
        resize(&mut c.dpre2, groups * e);
        c.dpre_h.clear();
        resize(&mut c.dpre_h, groups * e);
        for (k, &d) in dq_tot.iter().enumerate() {
            for j in k * e..(k + 1) * e {
                c.dpre2[j] = d * c.h[j] * sign(c.pre2[j]);
                let dh = d * c.w2[j];
                let de = if c.pre_h[j] > T::ZERO {
                    T::ONE
                } else {
                    c.h[j] + T::ONE
                };
                c.dpre_h[j] = dh * de;
            }
        }
        self.hyper_w2
            .backward(p, pooled, &c.dpre2, groups, g, Some(&mut c.dg_w2));
        self.hyper_b1
            .backward(p, pooled, &c.dpre_h, groups, g, Some(&mut c.dg_b1));
        // Per agent: dQ_i and dW1_i.
        dq.clear();
        resize(dq, rows);
        c.dpre1.clear();
        resize(&mut c.dpre1, rows * e);
        for (k, o) in offsets.windows(2).enumerate() {
            let (a, z) = (o[0] as usize, o[1] as usize);
            if a == z {
                continue;
            }
            let inv = T::ONE / T::from_f64((z - a) as f64);
            let dph = &c.dpre_h[k * e..(k + 1) * e];
            for i in a..z {
                let mut s = T::ZERO;
                for (j, &d) in dph.iter().enumerate() {
                    let r = i * e + j;
                    s += d * c.w1[r];
                    c.dpre1[r] = q[i] * inv * d * sign(c.pre1[r]);
                }
                dq[i] = s * inv;
            }
        }
        self.hyper_w1
            .backward(p, &c.hin, &c.dpre1, rows, g, Some(&mut c.dhin));
        let mut dgr = Vec::new();
        split_cols(&c.dhin, &mut [(&mut c.dg_rows, w), (&mut dgr, 2 * w)], rows);
        // dL/dG: the three per-group terms and every agent's share.
        c.dpooled.clear();
        resize(&mut c.dpooled, groups * 2 * w);
        for (k, o) in offsets.windows(2).enumerate() {
            let dp = &mut c.dpooled[k * 2 * w..(k + 1) * 2 * w];
            for (j, d) in dp.iter_mut().enumerate() {
                let r = k * 2 * w + j;
                *d = c.dg_v[r] + c.dg_w2[r] + c.dg_b1[r];
            }
            for i in o[0] as usize..o[1] as usize {
                for (d, &v) in dp.iter_mut().zip(&dgr[i * 2 * w..(i + 1) * 2 * w]) {
                    *d += v;
                }
            }
        }
        self.state
            .backward(p, x, offsets, &mut c.set, &c.dpooled, Some(&c.dg_rows), g);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    /// Groups of 3, 1 and 4 agents.
    const OFFSETS: [u32; 4] = [0, 3, 4, 8];

    fn net() -> MixerNet {
        MixerNet::new(&MixerConfig {
            state_embed: 3,
            embed: 4,
        })
        .unwrap()
    }

    #[test]
    fn mixer_gradients_match_finite_differences() {
        let m = net();
        let p: Vec<f64> = rand_vec(m.n_params(), 81).iter().map(|v| 1.5 * v).collect();
        let q: Vec<f64> = rand_vec(8, 82).iter().map(|v| 2.0 * v).collect();
        let x = rand_vec(8 * N_OWN, 83);
        let r = rand_vec(3, 84);
        let loss = |p: &[f64], q: &[f64]| {
            let mut c = MixerCache::default();
            m.forward(p, q, &x, &OFFSETS, &mut c);
            c.q_tot.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut c = MixerCache::default();
        m.forward(&p, &q, &x, &OFFSETS, &mut c);
        let mut g = m.layout.zeros::<f64>();
        let mut dq = Vec::new();
        m.backward(&p, &q, &x, &OFFSETS, &mut c, &r, &mut g, &mut dq);
        let fd = fd_grad(&p, |pp| loss(pp, &q));
        for spec in m.layout.specs() {
            let rg = spec.range();
            assert_grad_close(&format!("mixer wrt {}", spec.name), &g[rg.clone()], &fd[rg]);
        }
        assert_grad_close("mixer wrt Q_i", &dq, &fd_grad(&q, |qq| loss(&p, qq)));
    }

    #[test]
    fn q_tot_is_monotone_in_every_agent_and_ignores_their_order() {
        let m = net();
        let p = m.init(3);
        let q: Vec<f32> = (0..8).map(|k| k as f32 * 0.3 - 1.0).collect();
        let x: Vec<f32> = rand_vec(8 * N_OWN, 91).iter().map(|&v| v as f32).collect();
        let mut c = MixerCache::default();
        m.forward(&p, &q, &x, &OFFSETS, &mut c);
        let base = c.q_tot.clone();
        let mut dq = Vec::new();
        let mut g = m.layout.zeros::<f32>();
        m.backward(
            &p,
            &q,
            &x,
            &OFFSETS,
            &mut c,
            &[1.0, 1.0, 1.0],
            &mut g,
            &mut dq,
        );
        assert!(dq.iter().all(|&d| d >= 0.0), "{dq:?}");
        // Raising agent 5's value raises only its group's Q_tot.
        let mut up = q.clone();
        up[5] += 1.0;
        m.forward(&p, &up, &x, &OFFSETS, &mut c);
        assert!(c.q_tot[2] >= base[2] && c.q_tot[..2] == base[..2]);
        // Swapping agents 4 and 7 (values and states together) changes nothing.
        let (mut qs, mut xs) = (q.clone(), x.clone());
        qs.swap(4, 7);
        for j in 0..N_OWN {
            xs.swap(4 * N_OWN + j, 7 * N_OWN + j);
        }
        m.forward(&p, &qs, &xs, &OFFSETS, &mut c);
        assert!((c.q_tot[2] - base[2]).abs() < 1e-5);
    }
}
