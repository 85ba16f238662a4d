//! Softmax and log-softmax, forward and backward.
//!
//! - Row log-softmax, the policy head: logp_k = z_k - log Σ_l exp z_l. Backward, given
//!   g = dL/dlogp: dL/dz = g - p Σ_k g_k with p = exp(logp).
//! - Segment softmax, the attention weights α_j = softmax over the neighbours j of one robot
//!   (§IV-C): segments are given by offsets, an empty segment has no weights. Backward, given
//!   g = dL/dα: dL/ds_j = α_j (g_j - Σ_l α_l g_l).
//!
//! Both subtract the maximum before exponentiating, so no input overflows.

use super::real::Real;

/// Log-softmax of each row of length `width`, from `z` into `out`.
pub fn log_softmax_rows<T: Real>(z: &[T], width: usize, out: &mut [T]) {
    debug_assert_eq!(z.len(), out.len());
    for (zr, or) in z.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        log_softmax(zr, or);
    }
}

/// Log-softmax of one vector.
#[inline]
pub fn log_softmax<T: Real>(z: &[T], out: &mut [T]) {
    let m = z.iter().fold(z[0], |a, &b| a.max(b));
    let mut s = T::ZERO;
    for &v in z {
        s += (v - m).exp();
    }
    let lse = m + s.ln();
    for (o, &v) in out.iter_mut().zip(z) {
        *o = v - lse;
    }
}

/// dL/dz from dL/dlogp (`g`, overwritten in place) and the forward output `logp`.
pub fn log_softmax_rows_backward<T: Real>(logp: &[T], width: usize, g: &mut [T]) {
    debug_assert_eq!(logp.len(), g.len());
    for (lr, gr) in logp.chunks_exact(width).zip(g.chunks_exact_mut(width)) {
        let sum: T = gr.iter().copied().sum();
        for (gi, &l) in gr.iter_mut().zip(lr) {
            *gi -= l.exp() * sum;
        }
    }
}

/// α = softmax of `s` within each segment `offsets[b]..offsets[b + 1]`.
pub fn segment_softmax<T: Real>(s: &[T], offsets: &[u32], alpha: &mut [T]) {
    debug_assert_eq!(s.len(), alpha.len());
    for w in offsets.windows(2) {
        let (a, b) = (w[0] as usize, w[1] as usize);
        if a == b {
            continue;
        }
        let seg = &s[a..b];
        let m = seg.iter().fold(seg[0], |x, &y| x.max(y));
        let mut sum = T::ZERO;
        for (o, &v) in alpha[a..b].iter_mut().zip(seg) {
            *o = (v - m).exp();
            sum += *o;
        }
        for o in &mut alpha[a..b] {
            *o /= sum;
        }
    }
}

/// dL/ds from dL/dα (`g`, overwritten in place) and the forward output α.
pub fn segment_softmax_backward<T: Real>(alpha: &[T], offsets: &[u32], g: &mut [T]) {
    for w in offsets.windows(2) {
        let (a, b) = (w[0] as usize, w[1] as usize);
        let dot: T = alpha[a..b].iter().zip(&g[a..b]).map(|(&x, &y)| x * y).sum();
        for (gi, &al) in g[a..b].iter_mut().zip(&alpha[a..b]) {
            *gi = al * (*gi - dot);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};

    #[test]
    fn log_softmax_is_normalised_and_stable() {
        // Inputs whose exponentials overflow even f64.
        let mut out = [0.0f64; 3];
        log_softmax(&[1000.0, 1000.0, -1000.0], &mut out);
        let s: f64 = out.iter().map(|v| v.exp()).sum();
        assert!((s - 1.0).abs() < 1e-12);
        assert!((out[0] - 0.5f64.ln()).abs() < 1e-12);
        let mut out = [0.0f32; 3];
        log_softmax(&[90.0f32, 90.0, -90.0], &mut out);
        assert!(out.iter().all(|v| v.is_finite()));
        assert!((out[0] - 0.5f32.ln()).abs() < 1e-5);
    }

    #[test]
    fn log_softmax_gradient_matches_finite_differences() {
        let w = 6;
        let z: Vec<f64> = rand_vec(3 * w, 11).iter().map(|v| 3.0 * v).collect();
        let r = rand_vec(3 * w, 12);
        let loss = |q: &[f64]| {
            let mut o = vec![0.0; q.len()];
            log_softmax_rows(q, w, &mut o);
            o.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut lp = vec![0.0; z.len()];
        log_softmax_rows(&z, w, &mut lp);
        let mut g = r.clone();
        log_softmax_rows_backward(&lp, w, &mut g);
        assert_grad_close("log-softmax", &g, &fd_grad(&z, loss));
    }

    #[test]
    fn segment_softmax_gradient_matches_finite_differences() {
        // Segments of 3, 0, 1 and 4 elements.
        let offsets = [0u32, 3, 3, 4, 8];
        let s: Vec<f64> = rand_vec(8, 13).iter().map(|v| 2.0 * v).collect();
        let r = rand_vec(8, 14);
        let loss = |q: &[f64]| {
            let mut a = vec![0.0; q.len()];
            segment_softmax(q, &offsets, &mut a);
            a.iter().zip(&r).map(|(x, y)| x * y).sum::<f64>()
        };
        let mut a = vec![0.0; 8];
        segment_softmax(&s, &offsets, &mut a);
        assert!((a[0] + a[1] + a[2] - 1.0).abs() < 1e-12);
        assert_eq!(a[3], 1.0);
        let mut g = r.clone();
        segment_softmax_backward(&a, &offsets, &mut g);
        // The single-element segment has a constant weight: its gradient is exactly 0.
        assert_eq!(g[3], 0.0);
        assert_grad_close("segment softmax", &g, &fd_grad(&s, loss));
    }
}
