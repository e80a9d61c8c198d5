//! Slice kernels of the fused ops: softmax and GELU forward and backward on contiguous f32 data.
//!
//! Why plain Rust and not intrinsics: the workspace forbids `unsafe`, and LLVM vectorizes these loops by itself
//! once they are branch-free and keep no serial float reduction. [`pulp::Arch::dispatch`] runs each kernel inside
//! a function compiled for the best instruction set the CPU has (AVX-512 when pulp's `x86-v4` is on, which the
//! `fast-kernels` feature turns on, else AVX2 + FMA, else the baseline), chosen at run time, so one binary runs on
//! every x86-64 CPU.
//!
//! Why the results are the same bitwise on every CPU: Rust never contracts `a * b + c` into an FMA on its own and
//! every reduction below keeps [`LANES`] partial sums in a fixed order, so the vector width changes the speed and
//! not the floats.
//!
//! `exp` is Cephes' `expf` (range reduction by ln 2 split in two, a degree-5 polynomial; ≤ 2 ulp on the range
//! softmax uses), `erf` Abramowitz & Stegun 7.1.26 (absolute error ≤ 1.5 × 10⁻⁷: about one ulp of GELU's `1 + erf`
//! term for x ≥ 0, where GELU ≈ x; for x < 0 GELU's own value is small and the same absolute error is what the
//! tests bound); both are checked against `f64` in the tests.

/// Which instruction set a kernel runs on: the best the CPU has, or the x86-64 baseline (the tests' reference).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Isa {
    Best,
    #[cfg_attr(not(test), allow(dead_code))]
    Baseline,
}

/// `f` compiled for `isa` (`f` must be an `#[inline(always)]` closure, so that its loops are compiled inside pulp's
/// target-feature function and vectorize there).
#[inline(always)]
pub(crate) fn run<R>(isa: Isa, f: impl FnOnce() -> R) -> R {
    match isa {
        Isa::Best => pulp::Arch::new().dispatch(f),
        Isa::Baseline => f(),
    }
}

/// Partial sums kept by every reduction: one AVX-512 register of f32, two AVX2 registers.
pub const LANES: usize = 16;

/// Below this, `exp` returns exactly 0 (f32's normal range ends at e^−87.3): a masked attention score, after the
/// max is subtracted, gets weight 0 as it does with libm.
const EXP_LO: f32 = -87.336_55;
/// Above this, `exp` would overflow the exponent field (Cephes' `MAXLOGF` less the polynomial's slack).
const EXP_HI: f32 = 88.376_26;

/// e^x, branch-free (so that loops over it vectorize). NaN in, NaN out; below −87.34 (−∞ included) exactly 0.
/// Above 88.376 it saturates at ≈ 2.4 × 10³⁸ instead of overflowing to +∞, which no caller reaches: softmax
/// feeds it x − max ≤ 0 and GELU −x²/2 ≤ 0. Crate-private for that reason.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let xc = x.clamp(EXP_LO, EXP_HI);
    // n = round(x / ln 2); r = x − n ln 2 with ln 2 in two parts so that r is exact.
    let n = (xc * std::f32::consts::LOG2_E + 0.5).floor();
    let r = xc - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let r2 = r * r;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5; // Cephes' 5.0000001201e-1, which rounds to 0.5 in f32
    let e = p * r2 + r + 1.0;
    let pow2n = f32::from_bits(((n as i32 + 127) as u32) << 23);
    let y = e * pow2n;
    // `clamp` maps NaN to NaN, so only the underflow needs a select.
    if x < EXP_LO { 0.0 } else { y }
}

/// (erf(x/√2), e^(−x²/2)): GELU's CDF term and the Gaussian kernel its derivative needs, from one `exp`.
#[inline(always)]
fn erf_and_gauss(x: f32) -> (f32, f32) {
    let z = (x * std::f32::consts::FRAC_1_SQRT_2).abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let mut p = 1.061_405_4;
    p = p * t - 1.453_152;
    p = p * t + 1.421_413_8;
    p = p * t - 0.284_496_74;
    p = p * t + 0.254_829_6;
    p *= t;
    let g = exp(-0.5 * x * x);
    let erf_abs = 1.0 - p * g;
    (if x < 0.0 { -erf_abs } else { erf_abs }, g)
}

/// 1/√(2π).
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// GELU (exact, erf form): y = x Φ(x).
pub fn gelu(x: &[f32], y: &mut [f32]) {
    gelu_on(Isa::Best, x, y);
}

/// [`gelu`] on the instruction set `isa`.
pub(crate) fn gelu_on(isa: Isa, x: &[f32], y: &mut [f32]) {
    assert_eq!(x.len(), y.len());
    run(
        isa,
        #[inline(always)]
        || {
            for (y, &x) in y.iter_mut().zip(x) {
                let (erf, _) = erf_and_gauss(x);
                *y = 0.5 * x * (1.0 + erf);
            }
        },
    );
}

/// GELU's backward: dx = g (Φ(x) + x φ(x)).
pub fn gelu_backward(x: &[f32], g: &[f32], dx: &mut [f32]) {
    gelu_backward_on(Isa::Best, x, g, dx);
}

/// [`gelu_backward`] on the instruction set `isa`.
pub(crate) fn gelu_backward_on(isa: Isa, x: &[f32], g: &[f32], dx: &mut [f32]) {
    assert!(x.len() == g.len() && g.len() == dx.len());
    run(
        isa,
        #[inline(always)]
        || {
            for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(g) {
                let (erf, gauss) = erf_and_gauss(x);
                *dx = g * (0.5 * (1.0 + erf) + x * INV_SQRT_2PI * gauss);
            }
        },
    );
}

/// Softmax of `x`, read as `[outer, n, inner]` row-major, along the middle axis.
pub fn softmax(x: &[f32], y: &mut [f32], n: usize, inner: usize) {
    softmax_on(Isa::Best, x, y, n, inner);
}

/// [`softmax`] on the instruction set `isa`.
pub(crate) fn softmax_on(isa: Isa, x: &[f32], y: &mut [f32], n: usize, inner: usize) {
    assert_eq!(x.len(), y.len());
    let block = n * inner;
    if block == 0 {
        return;
    }
    assert_eq!(x.len() % block, 0);
    run(
        isa,
        #[inline(always)]
        || {
            if inner == 1 {
                for (x, y) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
                    softmax_row(x, y);
                }
            } else {
                let (mut m, mut s) = (vec![0.0f32; inner], vec![0.0f32; inner]);
                for (x, y) in x.chunks_exact(block).zip(y.chunks_exact_mut(block)) {
                    softmax_strided(x, y, inner, &mut m, &mut s);
                }
            }
        },
    );
}

/// Softmax's backward along the middle axis of `[outer, n, inner]`: dx = y ⊙ (g − Σ g ⊙ y), from the output y.
pub fn softmax_backward(y: &[f32], g: &[f32], dx: &mut [f32], n: usize, inner: usize) {
    softmax_backward_on(Isa::Best, y, g, dx, n, inner);
}

/// [`softmax_backward`] on the instruction set `isa`.
pub(crate) fn softmax_backward_on(isa: Isa, y: &[f32], g: &[f32], dx: &mut [f32], n: usize, inner: usize) {
    assert!(y.len() == g.len() && g.len() == dx.len());
    let block = n * inner;
    if block == 0 {
        return;
    }
    assert_eq!(y.len() % block, 0);
    run(
        isa,
        #[inline(always)]
        || {
            if inner == 1 {
                for ((y, g), dx) in y.chunks_exact(n).zip(g.chunks_exact(n)).zip(dx.chunks_exact_mut(n)) {
                    let dot = dot(y, g);
                    for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(g) {
                        *dx = y * (g - dot);
                    }
                }
            } else {
                let mut dot = vec![0.0f32; inner];
                for ((y, g), dx) in y.chunks_exact(block).zip(g.chunks_exact(block)).zip(dx.chunks_exact_mut(block))
                {
                    dot.fill(0.0);
                    for (y, g) in y.chunks_exact(inner).zip(g.chunks_exact(inner)) {
                        for ((d, &y), &g) in dot.iter_mut().zip(y).zip(g) {
                            *d += y * g;
                        }
                    }
                    for ((dx, y), g) in
                        dx.chunks_exact_mut(inner).zip(y.chunks_exact(inner)).zip(g.chunks_exact(inner))
                    {
                        for (((dx, &y), &g), &d) in dx.iter_mut().zip(y).zip(g).zip(&dot) {
                            *dx = y * (g - d);
                        }
                    }
                }
            }
        },
    );
}

/// LayerNorm over rows of width `d`: y = x̂ γ + β with x̂ = (x − μ) / √(σ² + ε). Also writes x̂ and 1/√(σ² + ε)
/// per row, which the backward reads.
pub fn layer_norm(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    y: &mut [f32],
    xhat: &mut [f32],
    rstd: &mut [f32],
) {
    layer_norm_on(Isa::Best, x, gamma, beta, eps, y, xhat, rstd);
}

/// [`layer_norm`] on the instruction set `isa`.
// The slices are the op's inputs and outputs, one each; a struct around them would only rename them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn layer_norm_on(
    isa: Isa,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    y: &mut [f32],
    xhat: &mut [f32],
    rstd: &mut [f32],
) {
    let d = gamma.len();
    assert!(d > 0 && beta.len() == d && x.len() == y.len() && x.len() == xhat.len() && x.len() == rstd.len() * d);
    run(
        isa,
        #[inline(always)]
        || {
            let inv_d = 1.0 / d as f32;
            for (((x, y), xh), r) in
                x.chunks_exact(d).zip(y.chunks_exact_mut(d)).zip(xhat.chunks_exact_mut(d)).zip(rstd.iter_mut())
            {
                let mean = sum(x) * inv_d;
                for (h, &v) in xh.iter_mut().zip(x) {
                    *h = v - mean;
                }
                let var = dot(xh, xh) * inv_d;
                *r = 1.0 / (var + eps).sqrt();
                for (((y, h), &g), &b) in y.iter_mut().zip(xh.iter_mut()).zip(gamma).zip(beta) {
                    *h *= *r;
                    *y = *h * g + b;
                }
            }
        },
    );
}

/// LayerNorm's backward from x̂, 1/√(σ² + ε) and the output's gradient g: dx = r (dx̂ − mean dx̂ − x̂ mean(dx̂ ⊙ x̂))
/// with dx̂ = g ⊙ γ; dγ = Σ_rows g ⊙ x̂ and dβ = Σ_rows g, summed in row order.
pub fn layer_norm_backward(
    g: &[f32],
    xhat: &[f32],
    rstd: &[f32],
    gamma: &[f32],
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    layer_norm_backward_on(Isa::Best, g, xhat, rstd, gamma, dx, dgamma, dbeta);
}

/// [`layer_norm_backward`] on the instruction set `isa`.
// The slices are the op's inputs and outputs, one each; a struct around them would only rename them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn layer_norm_backward_on(
    isa: Isa,
    g: &[f32],
    xhat: &[f32],
    rstd: &[f32],
    gamma: &[f32],
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    let d = gamma.len();
    assert!(d > 0 && g.len() == xhat.len() && g.len() == dx.len() && g.len() == rstd.len() * d);
    assert!(dgamma.len() == d && dbeta.len() == d);
    run(
        isa,
        #[inline(always)]
        || {
            let inv_d = 1.0 / d as f32;
            dgamma.fill(0.0);
            dbeta.fill(0.0);
            for (((g, h), dx), &r) in
                g.chunks_exact(d).zip(xhat.chunks_exact(d)).zip(dx.chunks_exact_mut(d)).zip(rstd.iter())
            {
                for ((((dg, db), &g), &h), dx) in
                    dgamma.iter_mut().zip(dbeta.iter_mut()).zip(g).zip(h).zip(dx.iter_mut())
                {
                    *dg += g * h;
                    *db += g;
                    *dx = g; // dx̂ without γ yet: γ is applied below, so that this loop keeps one multiply
                }
                for (dx, &gm) in dx.iter_mut().zip(gamma) {
                    *dx *= gm;
                }
                let a = sum(dx) * inv_d;
                let b = dot(dx, h) * inv_d;
                for (dx, &h) in dx.iter_mut().zip(h) {
                    *dx = r * (*dx - a - h * b);
                }
            }
        },
    );
}

/// Σ a with [`LANES`] partial sums, added up in a fixed order.
#[inline(always)]
fn sum(a: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let ca = a.chunks_exact(LANES);
    let ra = ca.remainder();
    for a in ca {
        for l in 0..LANES {
            acc[l] += a[l];
        }
    }
    for (l, &a) in ra.iter().enumerate() {
        acc[l] += a;
    }
    acc.iter().sum()
}

/// Σ a ⊙ b with [`LANES`] partial sums, added up in a fixed order.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (a, b) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += a[l] * b[l];
        }
    }
    for (l, (&a, &b)) in ra.iter().zip(rb).enumerate() {
        acc[l] += a * b;
    }
    acc.iter().sum()
}

/// One contiguous row: max, then exp and sum, then scale.
#[inline(always)]
fn softmax_row(x: &[f32], y: &mut [f32]) {
    let mut mx = [f32::NEG_INFINITY; LANES];
    let cx = x.chunks_exact(LANES);
    let rx = cx.remainder();
    for c in cx {
        for l in 0..LANES {
            mx[l] = if c[l] > mx[l] { c[l] } else { mx[l] };
        }
    }
    for (l, &v) in rx.iter().enumerate() {
        mx[l] = if v > mx[l] { v } else { mx[l] };
    }
    let m = mx.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    let mut acc = [0.0f32; LANES];
    let split = x.len() - rx.len();
    let (yb, yr) = y.split_at_mut(split);
    for (c, o) in x[..split].chunks_exact(LANES).zip(yb.chunks_exact_mut(LANES)) {
        for l in 0..LANES {
            let e = exp(c[l] - m);
            o[l] = e;
            acc[l] += e;
        }
    }
    for (l, (&v, o)) in rx.iter().zip(yr.iter_mut()).enumerate() {
        let e = exp(v - m);
        *o = e;
        acc[l] += e;
    }
    let inv = 1.0 / acc.iter().sum::<f32>();
    for o in y.iter_mut() {
        *o *= inv;
    }
}

/// One `[n, inner]` block along n: every column of `inner` is its own softmax, the columns side by side in the
/// vector lanes (the keypoint stem's spatial softmax: n pixels, K keypoint maps).
#[inline(always)]
fn softmax_strided(x: &[f32], y: &mut [f32], inner: usize, m: &mut [f32], s: &mut [f32]) {
    m.fill(f32::NEG_INFINITY);
    for row in x.chunks_exact(inner) {
        for (m, &v) in m.iter_mut().zip(row) {
            *m = if v > *m { v } else { *m };
        }
    }
    s.fill(0.0);
    for (row, out) in x.chunks_exact(inner).zip(y.chunks_exact_mut(inner)) {
        for (((o, &v), &m), s) in out.iter_mut().zip(row).zip(m.iter()).zip(s.iter_mut()) {
            let e = exp(v - m);
            *o = e;
            *s += e;
        }
    }
    for s in s.iter_mut() {
        *s = 1.0 / *s;
    }
    for out in y.chunks_exact_mut(inner) {
        for (o, &r) in out.iter_mut().zip(s.iter()) {
            *o *= r;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn erf64(x: f64) -> f64 {
        libm::erf(x)
    }

    #[test]
    fn exp_is_within_two_ulp_on_softmax_range_and_zero_below() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 87.0 * (i as f32 / 200_000.0) + 1.0;
            let got = exp(x) as f64;
            let want = (x as f64).exp();
            let ulp = (want as f32).next_up() as f64 - want as f32 as f64;
            worst = worst.max((got - want).abs() / ulp);
        }
        assert!(worst <= 2.0, "exp: {worst} ulp");
        assert_eq!(exp(-1e4), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn gelu_and_its_derivative_match_f64() {
        let xs: Vec<f32> = (0..4001).map(|i| -10.0 + i as f32 * 0.005).collect();
        let mut y = vec![0.0; xs.len()];
        gelu(&xs, &mut y);
        let g = vec![1.0; xs.len()];
        let mut dx = vec![0.0; xs.len()];
        gelu_backward(&xs, &g, &mut dx);
        for ((&x, &y), &d) in xs.iter().zip(&y).zip(&dx) {
            let x64 = x as f64;
            let cdf = 0.5 * (1.0 + erf64(x64 / std::f64::consts::SQRT_2));
            let pdf = (-0.5 * x64 * x64).exp() / (2.0 * std::f64::consts::PI).sqrt();
            assert!((y as f64 - x64 * cdf).abs() <= 2e-7 * x64.abs().max(1.0), "gelu({x}) = {y}");
            assert!((d as f64 - (cdf + x64 * pdf)).abs() <= 4e-7, "gelu'({x}) = {d}");
        }
    }

    /// Softmax along the middle axis in f64, the reference.
    fn softmax64(x: &[f32], n: usize, inner: usize) -> Vec<f64> {
        let mut y = vec![0.0f64; x.len()];
        for o in 0..x.len() / (n * inner) {
            for j in 0..inner {
                let at = |i: usize| o * n * inner + i * inner + j;
                let m = (0..n).map(|i| x[at(i)] as f64).fold(f64::NEG_INFINITY, f64::max);
                let s: f64 = (0..n).map(|i| (x[at(i)] as f64 - m).exp()).sum();
                for i in 0..n {
                    y[at(i)] = (x[at(i)] as f64 - m).exp() / s;
                }
            }
        }
        y
    }

    #[test]
    fn softmax_and_backward_match_f64_on_both_layouts() {
        for (outer, n, inner) in [(3, 57, 1), (2, 17, 1), (4, 1, 1), (2, 33, 8), (1, 5, 3)] {
            let len = outer * n * inner;
            let x: Vec<f32> = (0..len).map(|i| ((i * 7919 % 1000) as f32 / 100.0) - 5.0).collect();
            let g: Vec<f32> = (0..len).map(|i| ((i * 104_729 % 997) as f32 / 500.0) - 1.0).collect();
            let mut y = vec![0.0; len];
            softmax(&x, &mut y, n, inner);
            let want = softmax64(&x, n, inner);
            for (a, b) in y.iter().zip(&want) {
                assert!((*a as f64 - b).abs() <= 1e-6 * b.max(1e-3), "{outer}×{n}×{inner}: {a} vs {b}");
            }
            let mut dx = vec![0.0; len];
            softmax_backward(&y, &g, &mut dx, n, inner);
            for o in 0..outer {
                for j in 0..inner {
                    let at = |i: usize| o * n * inner + i * inner + j;
                    let dot: f64 = (0..n).map(|i| want[at(i)] * g[at(i)] as f64).sum();
                    for i in 0..n {
                        let d = want[at(i)] * (g[at(i)] as f64 - dot);
                        assert!(
                            (dx[at(i)] as f64 - d).abs() <= 1e-6,
                            "{outer}×{n}×{inner}: dx {} vs {d}",
                            dx[at(i)]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn layer_norm_and_backward_match_f64() {
        for d in [64usize, 7, 256] {
            let rows = 5;
            let x: Vec<f32> = (0..rows * d).map(|i| ((i * 7919 % 1000) as f32 / 250.0) - 2.0).collect();
            let g: Vec<f32> = (0..rows * d).map(|i| ((i * 104_729 % 997) as f32 / 500.0) - 1.0).collect();
            let gamma: Vec<f32> = (0..d).map(|j| 0.5 + j as f32 / d as f32).collect();
            let beta: Vec<f32> = (0..d).map(|j| j as f32 / d as f32 - 0.5).collect();
            let (mut y, mut xh, mut r) = (vec![0.0; rows * d], vec![0.0; rows * d], vec![0.0; rows]);
            layer_norm(&x, &gamma, &beta, 1e-5, &mut y, &mut xh, &mut r);
            let (mut dx, mut dg, mut db) = (vec![0.0; rows * d], vec![0.0; d], vec![0.0; d]);
            layer_norm_backward(&g, &xh, &r, &gamma, &mut dx, &mut dg, &mut db);
            let (mut dg64, mut db64) = (vec![0.0f64; d], vec![0.0f64; d]);
            for row in 0..rows {
                let xr: Vec<f64> = x[row * d..][..d].iter().map(|&v| v as f64).collect();
                let gr: Vec<f64> = g[row * d..][..d].iter().map(|&v| v as f64).collect();
                let mean = xr.iter().sum::<f64>() / d as f64;
                let var = xr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
                let rs = 1.0 / (var + 1e-5).sqrt();
                let h: Vec<f64> = xr.iter().map(|v| (v - mean) * rs).collect();
                let dh: Vec<f64> = (0..d).map(|j| gr[j] * gamma[j] as f64).collect();
                let a = dh.iter().sum::<f64>() / d as f64;
                let b = dh.iter().zip(&h).map(|(p, q)| p * q).sum::<f64>() / d as f64;
                for j in 0..d {
                    let want_y = h[j] * gamma[j] as f64 + beta[j] as f64;
                    assert!((y[row * d + j] as f64 - want_y).abs() < 1e-5, "y at d = {d}");
                    let want_dx = rs * (dh[j] - a - h[j] * b);
                    assert!((dx[row * d + j] as f64 - want_dx).abs() < 1e-4 * rs.max(1.0), "dx at d = {d}");
                    dg64[j] += gr[j] * h[j];
                    db64[j] += gr[j];
                }
            }
            for j in 0..d {
                assert!(
                    (dg[j] as f64 - dg64[j]).abs() < 1e-4 && (db[j] as f64 - db64[j]).abs() < 1e-5,
                    "dγ, dβ at d = {d}"
                );
            }
        }
    }

    /// Why a machine without AVX-512 computes what this one does: the vector width changes the speed, not the
    /// floats. Every kernel on the best instruction set this CPU has (pulp's run-time choice) and on the x86-64
    /// baseline, bitwise equal, on lengths with and without a remainder past the lanes.
    #[test]
    fn every_kernel_is_bitwise_the_same_on_every_instruction_set() {
        let data = |len: usize, seed: usize| -> Vec<f32> {
            (0..len).map(|i| ((((i + seed) * 7919) % 2003) as f32 / 1001.5 - 1.0) * 6.0).collect()
        };
        let both = |f: &dyn Fn(Isa) -> Vec<Vec<f32>>| {
            let (best, base) = (f(Isa::Best), f(Isa::Baseline));
            for (a, b) in best.iter().zip(&base) {
                assert!(
                    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "differs across instruction sets"
                );
            }
        };
        for (outer, n, inner) in [(3, 57, 1), (2, 16, 1), (2, 1024, 8), (1, 7, 5)] {
            let len = outer * n * inner;
            let (x, g) = (data(len, 1), data(len, 2));
            both(&|isa| {
                let (mut y, mut dx, mut gy, mut gdx) =
                    (vec![0.0; len], vec![0.0; len], vec![0.0; len], vec![0.0; len]);
                softmax_on(isa, &x, &mut y, n, inner);
                softmax_backward_on(isa, &y, &g, &mut dx, n, inner);
                gelu_on(isa, &x, &mut gy);
                gelu_backward_on(isa, &x, &g, &mut gdx);
                vec![y, dx, gy, gdx]
            });
        }
        for (rows, d) in [(57, 64), (3, 37)] {
            let (x, g) = (data(rows * d, 3), data(rows * d, 4));
            let (gamma, beta) = (data(d, 5), data(d, 6));
            both(&|isa| {
                let (mut y, mut h, mut r) = (vec![0.0; rows * d], vec![0.0; rows * d], vec![0.0; rows]);
                layer_norm_on(isa, &x, &gamma, &beta, 1e-5, &mut y, &mut h, &mut r);
                let (mut dx, mut dg, mut db) = (vec![0.0; rows * d], vec![0.0; d], vec![0.0; d]);
                layer_norm_backward_on(isa, &g, &h, &r, &gamma, &mut dx, &mut dg, &mut db);
                vec![y, h, r, dx, dg, db]
            });
        }
    }

    #[test]
    fn a_masked_score_gets_weight_exactly_zero() {
        let x = [0.5f32, -1.0e4, 1.5, -1.0e4];
        let mut y = [1.0f32; 4];
        softmax(&x, &mut y, 4, 1);
        assert_eq!((y[1], y[3]), (0.0, 0.0));
        assert!((y[0] + y[2] - 1.0).abs() < 1e-6);
    }
}
