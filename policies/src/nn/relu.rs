//! ReLU, y = max(0, x), applied in place; backward dL/dx = dL/dy · [y > 0].

use super::real::Real;

/// y = max(0, x) in place.
#[inline]
pub fn forward<T: Real>(x: &mut [T]) {
    for v in x {
        *v = v.max(T::ZERO);
    }
}

/// dL/dx from dL/dy (in place in `d`) and the layer's output `y`.
#[inline]
pub fn backward<T: Real>(y: &[T], d: &mut [T]) {
    debug_assert_eq!(y.len(), d.len());
    // A select and an unconditional store, so the loop vectorises.
    for (g, &o) in d.iter_mut().zip(y) {
        *g = if o > T::ZERO { *g } else { T::ZERO };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    #[test]
    fn relu_gradient_matches_finite_differences() {
        // Inputs kept at least 0.05 away from the kink.
        let x: Vec<f64> = rand_vec(40, 7)
            .into_iter()
            .map(|v| if v.abs() < 0.05 { v + 0.1 } else { v })
            .collect();
        let r = rand_vec(40, 8);
        let loss = |q: &[f64]| {
            let mut y = q.to_vec();
            forward(&mut y);
            y.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut y = x.clone();
        forward(&mut y);
        assert!(y.iter().all(|&v| v >= 0.0));
        let mut d = r.clone();
        backward(&y, &mut d);
        assert_grad_close("relu", &d, &fd_grad(&x, loss));
    }
}
