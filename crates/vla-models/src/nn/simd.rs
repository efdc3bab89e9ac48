//! Vectorizable `exp` for the softmax and SiLU loops. glibc's `expf` is scalar: at the bench
//! size the attention softmax alone takes ~70 M of them per forward (7.6 % of samples). The
//! kernel is Cephes' `expf` (range reduction by ln 2, degree-5 polynomial, ≤ 1 ulp over the
//! normal range), branch-free so that the loops compile to AVX-512 / AVX2 where the CPU has
//! them (detected at run time; the build targets baseline x86-64).

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Above: +inf; below: 0 (results under 2⁻¹²⁵ flush to zero, so `2^(n-1)` stays normal).
const HI: f32 = 88.722_83;
const LO: f32 = -86.643_39;

/// Adding it rounds a float in (-2²², 2²²) to an integer held in its low mantissa bits.
const SHIFTER: f32 = 12_582_912.0;

/// `e^x` to about 1 ulp; +inf above `HI`, 0 below `LO`, NaN for NaN. No float→int
/// conversion (Rust's saturating `as` does not vectorize): `n` comes out of the shifter's bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let c = x.clamp(LO, HI);
    let t = c * LOG2E + SHIFTER;
    let n = t - SHIFTER;
    let r = c - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1;
    let y = p * r * r + r + 1.0;
    // 2^(n-1) · 2 for n in [-125, 128], so n = 128 stays finite.
    let ni = t.to_bits().wrapping_sub(SHIFTER.to_bits()) as i32;
    let y = y * f32::from_bits(((ni + 126) as u32) << 23) * 2.0;
    if x > HI {
        f32::INFINITY
    } else if x < LO {
        0.0
    } else if x.is_nan() {
        x
    } else {
        y
    }
}

/// A function whose body (plain loops over [`exp`]) is compiled for AVX-512, AVX2 + FMA and
/// baseline x86-64, and run in the best the CPU has. Rust never contracts `a * b + c` into
/// an FMA, so the three give the same bits.
macro_rules! multiversion {
    ($name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn v4($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($arg: $ty),*) { body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the feature the function was compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { v3($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

// `xs = xs · scale + mask` in place, and its maximum into `max` (NaN skipped, `-inf` for an
// empty or all-`-inf` row): the softmax's first pass, in 16 lanes.
multiversion!(scale_mask_max(xs: &mut [f32], scale: f32, mask: &[f32], max: &mut f32) {
    let mut lanes = [f32::NEG_INFINITY; 16];
    let step = |l: &mut f32, x: &mut f32, m: f32| {
        let v = *x * scale + m;
        *x = v;
        *l = if v > *l { v } else { *l };
    };
    let mut chunks = xs.chunks_exact_mut(16);
    let mut masks = mask.chunks_exact(16);
    if mask.is_empty() {
        for c in &mut chunks {
            lanes.iter_mut().zip(c.iter_mut()).for_each(|(l, x)| step(l, x, 0.0));
        }
    } else {
        for (c, m) in (&mut chunks).zip(&mut masks) {
            lanes.iter_mut().zip(c.iter_mut()).zip(m).for_each(|((l, x), &m)| step(l, x, m));
        }
    }
    let tail_mask = masks.remainder().iter().copied().chain(std::iter::repeat(0.0));
    lanes.iter_mut().zip(chunks.into_remainder()).zip(tail_mask).for_each(|((l, x), m)| step(l, x, m));
    *max = lanes.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
});

// `xs = e^(xs - shift)` in place, and their sum into `sum` (16 lanes, then added in order).
multiversion!(exp_shifted_sum(xs: &mut [f32], shift: f32, sum: &mut f32) {
    let mut lanes = [0f32; 16];
    let mut chunks = xs.chunks_exact_mut(16);
    for c in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(c.iter_mut()) {
            *x = exp(*x - shift);
            *l += *x;
        }
    }
    for (l, x) in lanes.iter_mut().zip(chunks.into_remainder()) {
        *x = exp(*x - shift);
        *l += *x;
    }
    *sum = lanes.iter().sum();
});

multiversion!(silu_mul(gate: &[f32], up: &[f32], out: &mut [f32]) {
    for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
        *o = g / (1.0 + exp(-g)) * u;
    }
});

/// `erfc(z)` for `z ≥ 0`: Numerical Recipes' Chebyshev fit `t·exp(-z² + P(t))`, `t = 1/(1 + z/2)`,
/// relative error < 1.2e-7 over the whole range, so the GELU's negative tail keeps its
/// relative accuracy (no `1 + erf` cancellation).
#[inline(always)]
// The fit's coefficients as published, though f32 rounds their last digits.
#[allow(clippy::excessive_precision)]
fn erfc_nonneg(z: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = 0.170_872_77_f32;
    for c in [-0.822_152_23, 1.488_515_87, -1.135_203_98, 0.278_868_07, -0.186_288_06, 0.096_784_18, 0.374_091_96, 1.000_023_68] {
        p = p * t + c;
    }
    t * exp(-z * z - 1.265_512_23 + t * p)
}

/// timm's / torch's exact GELU, `x · Φ(x) = x/2 · erfc(-x/√2)`.
#[inline(always)]
pub fn gelu_erf(x: f32) -> f32 {
    let e = erfc_nonneg(x.abs() * std::f32::consts::FRAC_1_SQRT_2);
    0.5 * x * if x >= 0.0 { 2.0 - e } else { e }
}

/// `x` rounded to the nearest bf16, ties to even; NaN stays a (quiet) NaN.
#[inline(always)]
pub fn round_bf16(x: f32) -> u16 {
    let u = x.to_bits();
    let rounded = (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        ((u >> 16) as u16) | 0x40
    } else {
        rounded
    }
}

// `src` rounded to bf16 bits (to nearest, ties to even) into `dst`: the rows a bf16 product
// consumes, 16 lanes at a time.
multiversion!(round_to_bf16(src: &[f32], dst: &mut [u16]) {
    dst.iter_mut().zip(src).for_each(|(d, s)| *d = round_bf16(*s));
});

multiversion!(gelu_erf_inplace(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x = gelu_erf(*x);
    }
});

#[cfg(test)]
mod tests {
    use super::*;

    /// Against f64's `exp` over the whole normal range and the edges.
    #[test]
    fn exp_is_within_two_ulp_of_the_exact_value() {
        let mut worst = 0f64;
        let mut x = -86.6f32;
        while x < 88.5 {
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs());
            x += 0.001_37;
        }
        // 2 ulp of f32 is 2 · 2⁻²³ ≈ 2.4e-7 relative.
        assert!(worst < 2.4e-7, "worst relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp(100.0), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn vector_loops_match_the_scalar_kernel() {
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.173).collect();
        let mut got = xs.clone();
        exp_shifted_sum(&mut got, 3.0, &mut 0.0);
        for (g, x) in got.iter().zip(&xs) {
            assert_eq!(g.to_bits(), exp(x - 3.0).to_bits(), "x = {x}");
        }
        let up: Vec<f32> = xs.iter().map(|x| x * 0.5 - 1.0).collect();
        let mut out = vec![0f32; xs.len()];
        silu_mul(&xs, &up, &mut out);
        for ((o, g), u) in out.iter().zip(&xs).zip(&up) {
            let want = (*g as f64 / (1.0 + (-*g as f64).exp())) * *u as f64;
            assert!((*o as f64 - want).abs() <= 1e-6 * want.abs().max(1e-30) + 1e-37, "g = {g}: {o} vs {want}");
        }
    }

    /// The softmax's two fused passes against plain loops: the same values bit for bit, the
    /// maximum exact (a NaN skipped, masked scores at -inf), the sum to f32 rounding; rows of
    /// 0, 5 (all tail) and 1003 values.
    #[test]
    fn the_softmax_passes_match_plain_loops() {
        for n in [0usize, 5, 1003] {
            let xs: Vec<f32> = (0..n).map(|i| ((i * 7919) % 1000) as f32 * 0.01 - 5.0).collect();
            let mask: Vec<f32> = (0..n).map(|i| if i % 7 == 3 { f32::NEG_INFINITY } else { (i % 3) as f32 * 0.5 }).collect();
            for m in [&mask[..], &[][..]] {
                let mut got = xs.clone();
                if n > 4 {
                    got[4] = f32::NAN;
                }
                let want: Vec<f32> = got.iter().enumerate().map(|(i, x)| x * 0.3 + m.get(i).copied().unwrap_or(0.0)).collect();
                let mut max = 0.0;
                scale_mask_max(&mut got, 0.3, m, &mut max);
                assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
                let plain_max = want.iter().filter(|v| !v.is_nan()).fold(f32::NEG_INFINITY, |a, &b| a.max(b));
                assert_eq!(max, plain_max, "n {n}");
                // Without the NaN, the exps and their sum.
                got.iter_mut().filter(|v| v.is_nan()).for_each(|v| *v = 0.0);
                let before = got.clone();
                let mut sum = 0.0;
                exp_shifted_sum(&mut got, 1.5, &mut sum);
                for (g, x) in got.iter().zip(&before) {
                    assert_eq!(g.to_bits(), exp(x - 1.5).to_bits());
                }
                let want_sum: f64 = got.iter().map(|&v| v as f64).sum();
                assert!((sum as f64 - want_sum).abs() <= 1e-6 * want_sum.max(1e-30), "n {n}: {sum} vs {want_sum}");
            }
        }
    }

    /// Against f64's `erfc`-free form `x/2 · (1 + erf(x/√2))` computed from a series in f64.
    #[test]
    fn gelu_erf_matches_an_f64_reference() {
        // erf by its Taylor series (converges quickly for |y| ≤ 3), erfc by its continued
        // fraction beyond, both in f64.
        fn phi(x: f64) -> f64 {
            let y = x / std::f64::consts::SQRT_2;
            if y.abs() <= 3.0 {
                let (mut term, mut sum, mut n) = (y, y, 0.0);
                while term.abs() > 1e-18 {
                    n += 1.0;
                    term *= -y * y / n;
                    sum += term / (2.0 * n + 1.0);
                }
                0.5 * (1.0 + 2.0 / std::f64::consts::PI.sqrt() * sum)
            } else {
                let z = y.abs();
                let mut f = 0.0;
                for k in (1..60).rev() {
                    f = (k as f64 / 2.0) / (z + f);
                }
                let erfc = (-z * z).exp() / std::f64::consts::PI.sqrt() / (z + f);
                if y > 0.0 {
                    1.0 - 0.5 * erfc
                } else {
                    0.5 * erfc
                }
            }
        }
        let mut x = -12.0f32;
        while x < 12.0 {
            let (got, want) = (gelu_erf(x) as f64, x as f64 * phi(x as f64));
            // f32's rounding of z² = x²/2 carries into exp(-z²): relative error grows as x².
            let tol = 3e-7 * (1.0 + (x * x) as f64);
            assert!((got - want).abs() <= tol * want.abs() + 1e-30, "x = {x}: {got:e} vs {want:e}");
            x += 0.0071;
        }
        let mut v: Vec<f32> = (0..300).map(|i| i as f32 * 0.05 - 7.5).collect();
        let want: Vec<u32> = v.iter().map(|&x| gelu_erf(x).to_bits()).collect();
        gelu_erf_inplace(&mut v);
        assert_eq!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), want, "vector loop differs from the scalar kernel");
    }
}
