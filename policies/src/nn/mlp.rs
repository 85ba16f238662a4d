//! Multi-layer perceptron: Linear + ReLU for every hidden layer, a linear output layer.
//! Backward runs the layers in reverse, through ReLU's mask (`relu::backward`) and each
//! layer's `Linear::backward`.

use super::linear::Linear;
use super::param::ParamLayout;
use super::real::{resize, Real};
use super::relu;
use rand_chacha::ChaCha8Rng;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mlp {
    pub layers: Vec<Linear>,
}

/// Outputs of every layer (post-ReLU for the hidden ones) and backward scratch.
#[derive(Clone, Debug, Default)]
pub struct MlpCache<T> {
    pub outs: Vec<Vec<T>>,
    d: Vec<T>,
    d_next: Vec<T>,
}

impl<T: Real> MlpCache<T> {
    /// The network's output (the last layer's).
    pub fn output(&self) -> &[T] {
        self.outs.last().map_or(&[], |v| v.as_slice())
    }
}

impl Mlp {
    /// Layers `{name}.0`, `{name}.1`, ... of sizes n_in → hidden[0] → ... → n_out.
    pub fn new(
        layout: &mut ParamLayout,
        name: &str,
        n_in: usize,
        hidden: &[usize],
        n_out: usize,
    ) -> Self {
        let mut sizes = vec![n_in];
        sizes.extend_from_slice(hidden);
        sizes.push(n_out);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(k, w)| Linear::new(layout, &format!("{name}.{k}"), w[0], w[1]))
            .collect();
        Self { layers }
    }

    pub fn n_in(&self) -> usize {
        self.layers[0].n_in
    }
    pub fn n_out(&self) -> usize {
        self.layers.last().expect("at least one layer").n_out
    }

    /// Default initialisation, the output layer's weights scaled by `out_gain`.
    pub fn init(&self, params: &mut [f32], out_gain: f32, rng: &mut ChaCha8Rng) {
        let last = self.layers.len() - 1;
        for (k, l) in self.layers.iter().enumerate() {
            l.init(params, if k == last { out_gain } else { 1.0 }, rng);
        }
    }

    pub fn forward<T: Real>(&self, p: &[T], x: &[T], rows: usize, cache: &mut MlpCache<T>) {
        cache.outs.resize_with(self.layers.len(), Vec::new);
        let last = self.layers.len() - 1;
        for (k, l) in self.layers.iter().enumerate() {
            let (before, rest) = cache.outs.split_at_mut(k);
            let input = if k == 0 { x } else { &before[k - 1] };
            l.forward(p, input, rows, &mut rest[0]);
            if k < last {
                relu::forward(&mut rest[0]);
            }
        }
    }

    /// Accumulate parameter gradients into `g` from dL/d(output) `dy`, and write dL/dx into
    /// `dx` if given.
    #[allow(clippy::too_many_arguments)]
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        x: &[T],
        rows: usize,
        cache: &mut MlpCache<T>,
        dy: &[T],
        g: &mut [T],
        mut dx: Option<&mut Vec<T>>,
    ) {
        let MlpCache { outs, d, d_next } = cache;
        d.clear();
        d.extend_from_slice(dy);
        for k in (0..self.layers.len()).rev() {
            let input = if k == 0 { x } else { &outs[k - 1] };
            if k == 0 {
                self.layers[0].backward(p, input, d, rows, g, dx.take());
            } else {
                resize(d_next, rows * self.layers[k].n_in);
                self.layers[k].backward(p, input, d, rows, g, Some(d_next));
                relu::backward(&outs[k - 1], d_next);
                std::mem::swap(d, d_next);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    #[test]
    fn mlp_gradients_match_finite_differences() {
        let mut lay = ParamLayout::default();
        let mlp = Mlp::new(&mut lay, "mlp", 6, &[8, 7], 3);
        let rows = 4;
        let p = rand_vec(lay.len(), 31);
        let x = rand_vec(rows * 6, 32);
        let r = rand_vec(rows * 3, 33);
        let loss = |p: &[f64], x: &[f64]| {
            let mut c = MlpCache::default();
            mlp.forward(p, x, rows, &mut c);
            c.output().iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut c = MlpCache::default();
        mlp.forward(&p, &x, rows, &mut c);
        let mut g = lay.zeros::<f64>();
        let mut dx = Vec::new();
        mlp.backward(&p, &x, rows, &mut c, &r, &mut g, Some(&mut dx));
        assert_grad_close("mlp params", &g, &fd_grad(&p, |q| loss(q, &x)));
        assert_grad_close("mlp dx", &dx, &fd_grad(&x, |q| loss(&p, q)));
    }
}
