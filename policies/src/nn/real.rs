//! The scalar type of the networks and the three matrix products every layer needs.
//!
//! Everything in [`crate::nn`] is generic over [`Real`] so that one implementation serves two
//! purposes: `f32` for training and inference, `f64` for the finite-difference gradient
//! tests (whose central differences are then accurate to ~1e-9 instead of ~1e-3).
//!
//! Matrices are row-major slices. The products are the `matrixmultiply` crate's `sgemm` /
//! `dgemm` behind safe wrappers that check every slice length first.

use std::fmt::Debug;
use std::iter::Sum;
use std::ops::{Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Sub, SubAssign};

/// A floating-point scalar: `f32` or `f64`.
pub trait Real:
    Copy
    + Send
    + Sync
    + Debug
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Sum
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn max(self, other: Self) -> Self;
    fn min(self, other: Self) -> Self;
    fn is_finite(self) -> bool;

    /// C ← α A·B + β C with A m×k, B k×n, C m×n given by row and column strides.
    ///
    /// # Safety
    /// Every element addressed by the dimensions and strides must lie inside the buffers.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );
}

macro_rules! impl_real {
    ($t:ty, $gemm:path) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            #[inline]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline]
            fn ln(self) -> Self {
                <$t>::ln(self)
            }
            #[inline]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline]
            fn max(self, other: Self) -> Self {
                <$t>::max(self, other)
            }
            #[inline]
            fn min(self, other: Self) -> Self {
                <$t>::min(self, other)
            }
            #[inline]
            fn is_finite(self) -> bool {
                <$t>::is_finite(self)
            }
            #[inline]
            unsafe fn gemm_raw(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: *const Self,
                rsa: isize,
                csa: isize,
                b: *const Self,
                rsb: isize,
                csb: isize,
                beta: Self,
                c: *mut Self,
                rsc: isize,
                csc: isize,
            ) {
                // SAFETY: forwarded; the caller guarantees the buffers cover the strides.
                unsafe { $gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc) }
            }
        }
    };
}

impl_real!(f32, matrixmultiply::sgemm);
impl_real!(f64, matrixmultiply::dgemm);

#[inline]
fn beta<T: Real>(accumulate: bool) -> T {
    if accumulate {
        T::ONE
    } else {
        T::ZERO
    }
}

/// C (+)= A · B for the m×k operand A and the k×n operand B as laid out in `a` and `b` by
/// their (row, column) strides, C m×n row-major; the three products below are its layouts.
fn matmul_strided<T: Real>(
    (m, k, n): (usize, usize, usize),
    a: &[T],
    (rsa, csa): (usize, usize),
    b: &[T],
    (rsb, csb): (usize, usize),
    c: &mut [T],
    accumulate: bool,
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(T::ZERO);
        }
        return;
    }
    // SAFETY: every layout below spans exactly m·k elements of A and k·n of B (checked above),
    // C is row-major m×n.
    unsafe {
        T::gemm_raw(
            m,
            k,
            n,
            T::ONE,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            beta(accumulate),
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

/// Y (+)= X · Wᵀ with X m×k, W n×k, Y m×n (the forward product of a linear layer).
pub fn matmul_nt<T: Real>(
    m: usize,
    k: usize,
    n: usize,
    x: &[T],
    w: &[T],
    y: &mut [T],
    accumulate: bool,
) {
    // X (k, 1), Wᵀ (1, k).
    matmul_strided((m, k, n), x, (k, 1), w, (1, k), y, accumulate);
}

/// C (+)= A · B with A m×k, B k×n, C m×n (a linear layer's input gradient dX = dY · W).
pub fn matmul_nn<T: Real>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    b: &[T],
    c: &mut [T],
    accumulate: bool,
) {
    // A (k, 1), B (n, 1).
    matmul_strided((m, k, n), a, (k, 1), b, (n, 1), c, accumulate);
}

/// C (+)= Aᵀ · B with A k×m, B k×n, C m×n (a linear layer's weight gradient dW = dYᵀ · X).
pub fn matmul_tn<T: Real>(
    m: usize,
    k: usize,
    n: usize,
    a: &[T],
    b: &[T],
    c: &mut [T],
    accumulate: bool,
) {
    // Aᵀ (1, m), B (n, 1).
    matmul_strided((m, k, n), a, (1, m), b, (n, 1), c, accumulate);
}

/// Σ a_k b_k with eight partial sums (so the compiler can vectorise the reduction).
#[inline]
pub fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [T::ZERO; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = T::ZERO;
    for (&x, &y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Resize `v` to `len` elements (new ones zero) without shrinking its capacity.
#[inline]
pub fn resize<T: Real>(v: &mut Vec<T>, len: usize) {
    v.resize(len, T::ZERO);
}

/// Cast a slice to another scalar type.
pub fn cast<A: Real, B: Real>(x: &[A]) -> Vec<B> {
    x.iter().map(|&v| B::from_f64(v.to_f64())).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, k: usize, n: usize, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
            }
        }
        c
    }

    fn transpose(r: usize, c: usize, a: &[f64]) -> Vec<f64> {
        let mut t = vec![0.0; r * c];
        for i in 0..r {
            for j in 0..c {
                t[j * r + i] = a[i * c + j];
            }
        }
        t
    }

    #[test]
    fn products_match_the_naive_ones() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.71).cos()).collect();
        let want = naive(m, k, n, &a, &b);
        let close = |x: &[f64], y: &[f64]| x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-12);

        let mut c = vec![0.0; m * n];
        matmul_nn(m, k, n, &a, &b, &mut c, false);
        assert!(close(&c, &want));
        // Accumulating adds on top.
        matmul_nn(m, k, n, &a, &b, &mut c, true);
        assert!(close(&c, &want.iter().map(|v| 2.0 * v).collect::<Vec<_>>()));

        let bt = transpose(k, n, &b); // n×k
        let mut c = vec![7.0; m * n];
        matmul_nt(m, k, n, &a, &bt, &mut c, false);
        assert!(close(&c, &want));

        let at = transpose(m, k, &a); // k×m
        let mut c = vec![0.0; m * n];
        matmul_tn(m, k, n, &at, &b, &mut c, false);
        assert!(close(&c, &want));
    }

    #[test]
    fn dot_matches_the_plain_sum() {
        for n in [0, 1, 7, 8, 9, 130] {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).sin()).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).cos()).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - want).abs() < 1e-12, "n = {n}");
        }
    }

    #[test]
    fn empty_dimensions_are_fine() {
        let mut c = vec![3.0f32; 6];
        matmul_nt(2, 0, 3, &[], &[], &mut c, false);
        assert_eq!(c, vec![0.0; 6]);
        let mut c = vec![3.0f32; 6];
        matmul_nt(2, 0, 3, &[], &[], &mut c, true);
        assert_eq!(c, vec![3.0; 6]);
        matmul_tn::<f32>(0, 4, 0, &[], &[], &mut [], false);
    }
}
