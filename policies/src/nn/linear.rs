//! Fully connected layer y = x Wᵀ + b, forward and backward.
//!
//! W is stored `[out, in]` row-major (PyTorch's convention), b is `[out]`. Rows of x are
//! samples. Backward, given dL/dy:
//!   dL/dW += dyᵀ x,   dL/db += Σ_rows dy,   dL/dx = dy W.

use super::param::{uniform_fill, ParamLayout};
use super::real::{matmul_nn, matmul_nt, matmul_tn, resize, Real};
use rand_chacha::ChaCha8Rng;
use std::ops::Range;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Linear {
    pub n_in: usize,
    pub n_out: usize,
    pub w: Range<usize>,
    pub b: Range<usize>,
}

impl Linear {
    /// Register `{name}.weight` `[n_out, n_in]` and `{name}.bias` `[n_out]`.
    pub fn new(layout: &mut ParamLayout, name: &str, n_in: usize, n_out: usize) -> Self {
        let w = layout.add(&format!("{name}.weight"), &[n_out, n_in]);
        let b = layout.add(&format!("{name}.bias"), &[n_out]);
        Self { n_in, n_out, w, b }
    }

    /// PyTorch's default initialisation, U(-1/√in, 1/√in) for weights and bias, with the
    /// weights multiplied by `gain` (0.01 for the policy's output layer, so that the initial
    /// policy is close to uniform).
    pub fn init(&self, params: &mut [f32], gain: f32, rng: &mut ChaCha8Rng) {
        let bound = 1.0 / (self.n_in as f32).sqrt();
        uniform_fill(&mut params[self.w.clone()], bound * gain, rng);
        if gain < 1.0 {
            params[self.b.clone()].fill(0.0);
        } else {
            uniform_fill(&mut params[self.b.clone()], bound, rng);
        }
    }

    /// y = x Wᵀ + b for `rows` rows of x; `y` is resized to rows × n_out.
    pub fn forward<T: Real>(&self, p: &[T], x: &[T], rows: usize, y: &mut Vec<T>) {
        debug_assert_eq!(x.len(), rows * self.n_in);
        resize(y, rows * self.n_out);
        let b = &p[self.b.clone()];
        for row in y.chunks_exact_mut(self.n_out) {
            row.copy_from_slice(b);
        }
        matmul_nt(rows, self.n_in, self.n_out, x, &p[self.w.clone()], y, true);
    }

    /// Accumulate dW, db into `g` (same layout as the parameters) and, if asked, write
    /// dL/dx (rows × n_in) into `dx`.
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        x: &[T],
        dy: &[T],
        rows: usize,
        g: &mut [T],
        dx: Option<&mut Vec<T>>,
    ) {
        debug_assert_eq!(dy.len(), rows * self.n_out);
        matmul_tn(
            self.n_out,
            rows,
            self.n_in,
            dy,
            x,
            &mut g[self.w.clone()],
            true,
        );
        let gb = &mut g[self.b.clone()];
        for row in dy.chunks_exact(self.n_out) {
            for (a, &d) in gb.iter_mut().zip(row) {
                *a += d;
            }
        }
        if let Some(dx) = dx {
            resize(dx, rows * self.n_in);
            matmul_nn(
                rows,
                self.n_out,
                self.n_in,
                dy,
                &p[self.w.clone()],
                dx,
                false,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    /// L = Σ R ⊙ y for a fixed random R: dL/dy = R.
    fn loss(l: &Linear, p: &[f64], x: &[f64], rows: usize, r: &[f64]) -> f64 {
        let mut y = Vec::new();
        l.forward(p, x, rows, &mut y);
        y.iter().zip(r).map(|(a, b)| a * b).sum()
    }

    #[test]
    fn forward_is_x_w_transpose_plus_b() {
        let mut lay = ParamLayout::default();
        let l = Linear::new(&mut lay, "l", 2, 3);
        // W = [[1,2],[3,4],[5,6]], b = [0.5, -1, 2]
        let p = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5, -1.0, 2.0];
        let mut y = Vec::new();
        l.forward(&p, &[1.0f64, -1.0, 0.0, 2.0], 2, &mut y);
        assert_eq!(y, vec![-0.5, -2.0, 1.0, 4.5, 7.0, 14.0]);
    }

    #[test]
    fn gradients_match_finite_differences() {
        let mut lay = ParamLayout::default();
        let l = Linear::new(&mut lay, "l", 5, 4);
        let rows = 3;
        let p = rand_vec(lay.len(), 1);
        let x = rand_vec(rows * 5, 2);
        let r = rand_vec(rows * 4, 3);
        let mut g = lay.zeros::<f64>();
        let mut dx = Vec::new();
        l.backward(&p, &x, &r, rows, &mut g, Some(&mut dx));
        let fd_p = fd_grad(&p, |q| loss(&l, q, &x, rows, &r));
        assert_grad_close("linear dW, db", &g, &fd_p);
        let fd_x = fd_grad(&x, |q| loss(&l, &p, q, rows, &r));
        assert_grad_close("linear dx", &dx, &fd_x);
    }
}
