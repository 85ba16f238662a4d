//! The action-attention block of §IV-C, forward and backward.
//!
//! For robot i with neighbour embeddings e_j (j ∈ N_i) and the neighbours' last action
//! distributions A_j:
//!
//!   q_j = W_q e_j + b_q            (query, 130 entries: "awareness" of each action)
//!   l_j = W_l e_j + b_l            (value)
//!   s_j = q_jᵀ A_j / √130          (key k_j = A_j, scaled dot product, d_k = |q_j| = 130)
//!   α_j = softmax_{j ∈ N_i}(s_j)
//!   c_i = Σ_j α_j l_j              (c_i = 0 when N_i is empty)
//!
//! [`Pooling::Mean`] is the plain-PPO ablation: the same value layer, no query, no keys, and
//! uniform weights α_j = 1/|N_i|, i.e. c_i = mean_j l_j.
//!
//! Neighbours are packed: row m of `e` / `keys` belongs to sample b for
//! `offsets[b] ≤ m < offsets[b + 1]`.
//!
//! Backward, given dL/dc_i:
//!   dL/dl_j = α_j dc_i,  dL/dα_j = dc_iᵀ l_j,  dL/ds_j = α_j (dL/dα_j - Σ_l α_l dL/dα_l),
//!   dL/dq_j = dL/ds_j A_j / √130, then through the two linear layers to dL/de_j.

use super::linear::Linear;
use super::param::ParamLayout;
use super::real::{dot, resize, Real};
use super::softmax::{segment_softmax, segment_softmax_backward};
use murmur_world::N_ACTIONS;
use serde::{Deserialize, Serialize};

/// How neighbour values are pooled into c_i.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Pooling {
    /// Action attention: α_j = softmax(q_jᵀ A_j / √130).
    Action,
    /// Plain PPO: α_j = 1/|N_i|.
    Mean,
}

/// 1/√d_k with d_k = 130.
pub fn key_scale<T: Real>() -> T {
    T::ONE / T::from_f64(N_ACTIONS as f64).sqrt()
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Attention {
    pub pooling: Pooling,
    /// W_q, b_q (only for [`Pooling::Action`]).
    pub query: Option<Linear>,
    /// W_l, b_l.
    pub value: Linear,
}

/// Forward intermediates and backward scratch of one batch.
#[derive(Clone, Debug, Default)]
pub struct AttentionCache<T> {
    /// Queries, M × 130.
    pub q: Vec<T>,
    /// Values, M × d_l.
    pub l: Vec<T>,
    /// Scores s_j, M.
    pub s: Vec<T>,
    /// Weights α_j, M.
    pub alpha: Vec<T>,
    /// Pooled c_i, B × d_l.
    pub c: Vec<T>,
    dl: Vec<T>,
    dq: Vec<T>,
    dalpha: Vec<T>,
    de_q: Vec<T>,
}

impl Attention {
    /// Register `{name}.query.*` (action attention only) and `{name}.value.*`.
    pub fn new(
        layout: &mut ParamLayout,
        name: &str,
        pooling: Pooling,
        d_embed: usize,
        d_value: usize,
    ) -> Self {
        let query = (pooling == Pooling::Action)
            .then(|| Linear::new(layout, &format!("{name}.query"), d_embed, N_ACTIONS));
        let value = Linear::new(layout, &format!("{name}.value"), d_embed, d_value);
        Self {
            pooling,
            query,
            value,
        }
    }

    pub fn d_value(&self) -> usize {
        self.value.n_out
    }

    /// c (B × d_l) from neighbour embeddings `e` (M × d_e) and keys (M × 130; ignored by
    /// mean pooling and may then be empty).
    pub fn forward<T: Real>(
        &self,
        p: &[T],
        e: &[T],
        keys: &[T],
        offsets: &[u32],
        cache: &mut AttentionCache<T>,
    ) {
        let m = *offsets.last().expect("offsets has B + 1 entries") as usize;
        let b = offsets.len() - 1;
        let dl = self.d_value();
        self.value.forward(p, e, m, &mut cache.l);
        resize(&mut cache.alpha, m);
        match &self.query {
            Some(query) => {
                debug_assert_eq!(keys.len(), m * N_ACTIONS);
                query.forward(p, e, m, &mut cache.q);
                resize(&mut cache.s, m);
                let scale = key_scale::<T>();
                for ((s, q), k) in cache
                    .s
                    .iter_mut()
                    .zip(cache.q.chunks_exact(N_ACTIONS))
                    .zip(keys.chunks_exact(N_ACTIONS))
                {
                    *s = dot(q, k) * scale;
                }
                segment_softmax(&cache.s, offsets, &mut cache.alpha);
            }
            None => {
                for w in offsets.windows(2) {
                    let (a, z) = (w[0] as usize, w[1] as usize);
                    let inv = T::ONE / T::from_f64((z - a).max(1) as f64);
                    cache.alpha[a..z].fill(inv);
                }
            }
        }
        cache.c.clear();
        resize(&mut cache.c, b * dl);
        for (bi, w) in offsets.windows(2).enumerate() {
            let c = &mut cache.c[bi * dl..(bi + 1) * dl];
            for j in w[0] as usize..w[1] as usize {
                let a = cache.alpha[j];
                for (ci, &lv) in c.iter_mut().zip(&cache.l[j * dl..(j + 1) * dl]) {
                    *ci += a * lv;
                }
            }
        }
    }

    /// Accumulate the parameter gradients into `g` and write dL/de (M × d_e) into `de`,
    /// given dL/dc (B × d_l).
    #[allow(clippy::too_many_arguments)]
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        e: &[T],
        keys: &[T],
        offsets: &[u32],
        cache: &mut AttentionCache<T>,
        dc: &[T],
        g: &mut [T],
        de: &mut Vec<T>,
    ) {
        let m = *offsets.last().expect("offsets has B + 1 entries") as usize;
        let dl = self.d_value();
        resize(&mut cache.dl, m * dl);
        resize(&mut cache.dalpha, m);
        for (bi, w) in offsets.windows(2).enumerate() {
            let dcb = &dc[bi * dl..(bi + 1) * dl];
            for j in w[0] as usize..w[1] as usize {
                let a = cache.alpha[j];
                let lj = &cache.l[j * dl..(j + 1) * dl];
                cache.dalpha[j] = dot(dcb, lj);
                for (d, &x) in cache.dl[j * dl..(j + 1) * dl].iter_mut().zip(dcb) {
                    *d = a * x;
                }
            }
        }
        self.value.backward(p, e, &cache.dl, m, g, Some(de));
        if let Some(query) = &self.query {
            segment_softmax_backward(&cache.alpha, offsets, &mut cache.dalpha);
            resize(&mut cache.dq, m * N_ACTIONS);
            let scale = key_scale::<T>();
            for ((dq, k), &ds) in cache
                .dq
                .chunks_exact_mut(N_ACTIONS)
                .zip(keys.chunks_exact(N_ACTIONS))
                .zip(&cache.dalpha)
            {
                let f = ds * scale;
                for (d, &kv) in dq.iter_mut().zip(k) {
                    *d = f * kv;
                }
            }
            query.backward(p, e, &cache.dq, m, g, Some(&mut cache.de_q));
            for (a, &b) in de.iter_mut().zip(&cache.de_q) {
                *a += b;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    /// Neighbour counts 2, 0, 1, 3 (a robot without neighbours included).
    const OFFSETS: [u32; 5] = [0, 2, 2, 3, 6];

    fn keys(m: usize) -> Vec<f64> {
        // Random probability vectors.
        let raw = rand_vec(m * N_ACTIONS, 21);
        let mut k: Vec<f64> = raw.iter().map(|v| (2.0 * v).exp()).collect();
        for row in k.chunks_exact_mut(N_ACTIONS) {
            let s: f64 = row.iter().sum();
            row.iter_mut().for_each(|v| *v /= s);
        }
        k
    }

    fn check(pooling: Pooling) {
        let (de_dim, dl) = (5, 4);
        let mut lay = ParamLayout::default();
        let att = Attention::new(&mut lay, "att", pooling, de_dim, dl);
        // Larger weights so that the attention weights are far from uniform.
        let p: Vec<f64> = rand_vec(lay.len(), 22).iter().map(|v| 3.0 * v).collect();
        let m = OFFSETS[4] as usize;
        let e = rand_vec(m * de_dim, 23);
        let k = keys(m);
        let r = rand_vec(4 * dl, 24);
        let loss = |p: &[f64], e: &[f64]| {
            let mut c = AttentionCache::default();
            att.forward(p, e, &k, &OFFSETS, &mut c);
            c.c.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut cache = AttentionCache::default();
        att.forward(&p, &e, &k, &OFFSETS, &mut cache);
        // No neighbours: c = 0 exactly, not NaN.
        assert!(cache.c[dl..2 * dl].iter().all(|&v| v == 0.0));
        let s: f64 = cache.alpha[3..6].iter().sum();
        assert!((s - 1.0).abs() < 1e-12);
        let mut g = lay.zeros::<f64>();
        let mut de = Vec::new();
        att.backward(&p, &e, &k, &OFFSETS, &mut cache, &r, &mut g, &mut de);
        assert_grad_close(
            &format!("{pooling:?} attention params"),
            &g,
            &fd_grad(&p, |q| loss(q, &e)),
        );
        assert_grad_close(
            &format!("{pooling:?} attention de"),
            &de,
            &fd_grad(&e, |q| loss(&p, q)),
        );
    }

    #[test]
    fn action_attention_gradients_match_finite_differences() {
        check(Pooling::Action);
    }

    #[test]
    fn mean_pooling_gradients_match_finite_differences() {
        check(Pooling::Mean);
    }

    #[test]
    fn attention_prefers_the_neighbour_whose_key_matches_the_query() {
        // One embedding dim, query = W_q e with W_q = 100·onehot(7): the neighbour whose
        // last distribution puts its mass on action 7 gets (almost) all the weight.
        let mut lay = ParamLayout::default();
        let att = Attention::new(&mut lay, "a", Pooling::Action, 1, 1);
        let mut p = lay.zeros::<f64>();
        let q = att.query.as_ref().unwrap();
        p[q.w.start + 7] = 100.0;
        p[att.value.w.start] = 1.0;
        let e = vec![1.0, 2.0]; // values l = e
        let mut k = vec![0.0; 2 * N_ACTIONS];
        k[3] = 1.0; // neighbour 0 "intends" action 3
        k[N_ACTIONS + 7] = 1.0; // neighbour 1 action 7
        let mut c = AttentionCache::default();
        att.forward(&p, &e, &k, &[0, 2], &mut c);
        assert!(c.alpha[1] > 0.99, "{:?}", c.alpha);
        assert!((c.c[0] - 2.0).abs() < 0.02);
    }
}
