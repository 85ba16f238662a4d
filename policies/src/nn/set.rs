//! A permutation-invariant set encoder: the global state of a step as one vector, whatever
//! the number of robots (10–50 and more), for the centralized critic (`mappo`) and the QMIX
//! mixing network.
//!
//! For the rows x_j of one group (e.g. every robot's own features at one step):
//!
//! ```text
//!   g_j = ReLU(W x_j + b)                       width w
//!   G   = [mean_j g_j, max_j g_j]               2w   (0 for an empty group)
//! ```
//!
//! Mean pooling says what the flock does on average (its offset from the target, its
//! velocity, how crowded its LiDAR is); max pooling keeps the extremes a mean washes out
//! (the one robot that is about to hit an obstacle, the farthest straggler). Both are
//! invariant to the order of the rows and defined for any count.
//!
//! Backward, given dL/dG (and optionally a direct dL/dg_j from a consumer of the per-row
//! embeddings, as the mixer's hypernetwork is): dL/dg_j = dmean / |group| + [j = argmax] dmax
//! (per column) + the direct term, then through the ReLU and the linear layer.

use super::linear::Linear;
use super::param::ParamLayout;
use super::real::{resize, Real};
use super::relu;
use rand_chacha::ChaCha8Rng;

/// No row (an empty group's argmax).
const NONE: u32 = u32::MAX;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SetPool {
    pub embed: Linear,
}

/// Forward intermediates and backward scratch.
#[derive(Clone, Debug, Default)]
pub struct SetPoolCache<T> {
    /// g_j, rows × w (post-ReLU).
    pub g: Vec<T>,
    /// G, groups × 2w: the mean in the first w columns, the max in the last w.
    pub pooled: Vec<T>,
    /// Per group and column, the row that holds the max.
    argmax: Vec<u32>,
    dg: Vec<T>,
}

impl SetPool {
    /// Register `{name}.weight` `[width, n_in]` and `{name}.bias`.
    pub fn new(layout: &mut ParamLayout, name: &str, n_in: usize, width: usize) -> Self {
        Self {
            embed: Linear::new(layout, name, n_in, width),
        }
    }

    pub fn width(&self) -> usize {
        self.embed.n_out
    }

    /// Width of G.
    pub fn out_width(&self) -> usize {
        2 * self.embed.n_out
    }

    pub fn init(&self, p: &mut [f32], rng: &mut ChaCha8Rng) {
        self.embed.init(p, 1.0, rng);
    }

    /// G of every group of rows `x` (rows × n_in); group k is rows
    /// `offsets[k]..offsets[k + 1]`.
    pub fn forward<T: Real>(&self, p: &[T], x: &[T], offsets: &[u32], c: &mut SetPoolCache<T>) {
        let rows = *offsets.last().expect("offsets has groups + 1 entries") as usize;
        let groups = offsets.len() - 1;
        let w = self.width();
        self.embed.forward(p, x, rows, &mut c.g);
        relu::forward(&mut c.g);
        c.pooled.clear();
        resize(&mut c.pooled, groups * 2 * w);
        c.argmax.clear();
        c.argmax.resize(groups * w, NONE);
        for (k, o) in offsets.windows(2).enumerate() {
            let (a, z) = (o[0] as usize, o[1] as usize);
            if a == z {
                continue;
            }
            let (mean, max) = c.pooled[k * 2 * w..(k + 1) * 2 * w].split_at_mut(w);
            let arg = &mut c.argmax[k * w..(k + 1) * w];
            max.copy_from_slice(&c.g[a * w..(a + 1) * w]);
            arg.fill(a as u32);
            for j in a..z {
                let row = &c.g[j * w..(j + 1) * w];
                for col in 0..w {
                    mean[col] += row[col];
                    if row[col] > max[col] {
                        max[col] = row[col];
                        arg[col] = j as u32;
                    }
                }
            }
            let inv = T::ONE / T::from_f64((z - a) as f64);
            mean.iter_mut().for_each(|m| *m *= inv);
        }
    }

    /// Accumulate the parameter gradients into `grad` from dL/dG (`dpooled`, groups × 2w)
    /// and, if given, a direct dL/dg (`dg_direct`, rows × w).
    #[allow(clippy::too_many_arguments)]
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        x: &[T],
        offsets: &[u32],
        c: &mut SetPoolCache<T>,
        dpooled: &[T],
        dg_direct: Option<&[T]>,
        grad: &mut [T],
    ) {
        let rows = *offsets.last().expect("offsets has groups + 1 entries") as usize;
        let w = self.width();
        let SetPoolCache { g, argmax, dg, .. } = c;
        dg.clear();
        match dg_direct {
            Some(d) => {
                debug_assert_eq!(d.len(), rows * w);
                dg.extend_from_slice(d);
            }
            None => resize(dg, rows * w),
        }
        for (k, o) in offsets.windows(2).enumerate() {
            let (a, z) = (o[0] as usize, o[1] as usize);
            if a == z {
                continue;
            }
            let (dmean, dmax) = dpooled[k * 2 * w..(k + 1) * 2 * w].split_at(w);
            let inv = T::ONE / T::from_f64((z - a) as f64);
            for j in a..z {
                for (d, &m) in dg[j * w..(j + 1) * w].iter_mut().zip(dmean) {
                    *d += m * inv;
                }
            }
            for (col, &j) in argmax[k * w..(k + 1) * w].iter().enumerate() {
                dg[j as usize * w + col] += dmax[col];
            }
        }
        relu::backward(g, dg);
        self.embed.backward(p, x, dg, rows, grad, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    /// Groups of 3, 0, 1 and 4 rows.
    const OFFSETS: [u32; 5] = [0, 3, 3, 4, 8];

    #[test]
    fn set_pool_gradients_match_finite_differences() {
        let (n_in, w) = (5, 4);
        let mut lay = ParamLayout::default();
        let sp = SetPool::new(&mut lay, "s", n_in, w);
        let p: Vec<f64> = rand_vec(lay.len(), 51).iter().map(|v| 2.0 * v).collect();
        let x = rand_vec(8 * n_in, 52);
        let r = rand_vec(4 * 2 * w, 53);
        let direct = rand_vec(8 * w, 54);
        // L = Σ R ⊙ G + Σ D ⊙ g: both backward inputs at once.
        let loss = |q: &[f64]| {
            let mut c = SetPoolCache::default();
            sp.forward(q, &x, &OFFSETS, &mut c);
            let a: f64 = c.pooled.iter().zip(&r).map(|(a, b)| a * b).sum();
            a + c.g.iter().zip(&direct).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut c = SetPoolCache::default();
        sp.forward(&p, &x, &OFFSETS, &mut c);
        // The empty group pools to 0; the one-row group's mean and max are that row.
        assert!(c.pooled[2 * w..4 * w].iter().all(|&v| v == 0.0));
        assert_eq!(&c.pooled[4 * w..5 * w], &c.g[3 * w..4 * w]);
        assert_eq!(&c.pooled[5 * w..6 * w], &c.g[3 * w..4 * w]);
        let mut g = lay.zeros::<f64>();
        sp.backward(&p, &x, &OFFSETS, &mut c, &r, Some(&direct), &mut g);
        assert_grad_close("set pool params", &g, &fd_grad(&p, loss));
    }

    #[test]
    fn pooling_ignores_the_order_of_the_rows() {
        let mut lay = ParamLayout::default();
        let sp = SetPool::new(&mut lay, "s", 3, 6);
        let p = rand_vec(lay.len(), 61);
        let x = rand_vec(4 * 3, 62);
        let mut swapped = x.clone();
        swapped[..3].copy_from_slice(&x[9..]);
        swapped[9..].copy_from_slice(&x[..3]);
        let (mut a, mut b) = (SetPoolCache::default(), SetPoolCache::default());
        sp.forward(&p, &x, &[0, 4], &mut a);
        sp.forward(&p, &swapped, &[0, 4], &mut b);
        for (u, v) in a.pooled.iter().zip(&b.pooled) {
            assert!((u - v).abs() < 1e-12);
        }
    }
}
