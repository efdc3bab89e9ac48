//! The cores' physical peak per kernel tier: a loop of the tier's multiply-add on independent
//! chains held in registers (no memory operands), one thread per core. AVX2 and AVX-512 f32
//! run `vfmadd231ps`, AVX512-BF16 `vdpbf16ps`, AMX `tdpbf16ps` on tiles loaded once. The
//! bench rows divide their rate by the probe of the tier they ran on.

use std::time::Instant;

use vla_models::nn::tier::Tier;

/// Multiply-adds per chain per probe call: long enough (~30–100 ms) to swamp thread start-up
/// and a VM's scheduling noise (at 2 M, Zen 4's probe read 100–230 GFLOP/s run to run, below
/// what our own `vdpbf16ps` kernel measured).
const ITERS: u64 = 6_000_000;

/// Independent chains of the zmm probes: 24 of the 32 registers, so that neither a two-pipe
/// core (Zen 4) nor a long-latency `vdpbf16ps` runs short of work in flight.
const ZMM_CHAINS: usize = 24;

/// GFLOP/s of `tier`'s probe on every core at once (best of 5), or `None` where the CPU lacks
/// the tier (or it has no probe: plain Rust).
pub(crate) fn probe(tier: Tier) -> Option<f64> {
    if !tier.available() {
        return None;
    }
    let flops_per_iter = match tier {
        Tier::Scalar => return None,
        Tier::Avx2 => 12.0 * 8.0 * 2.0,
        Tier::Avx512 => ZMM_CHAINS as f64 * 16.0 * 2.0,
        Tier::Avx512Bf16 => ZMM_CHAINS as f64 * 16.0 * 4.0,
        Tier::Amx => 4.0 * 16.0 * 16.0 * 32.0 * 2.0,
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let iters = if tier == Tier::Amx { ITERS / 8 } else { ITERS };
    let mut best = 0f64;
    for _ in 0..5 {
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| run(tier, iters));
            }
        });
        let flops = flops_per_iter * iters as f64 * threads as f64;
        best = best.max(flops / t.elapsed().as_secs_f64() / 1e9);
    }
    Some((best * 10.0).round() / 10.0)
}

#[cfg(target_arch = "x86_64")]
fn run(tier: Tier, iters: u64) {
    // SAFETY: `probe` checked that the CPU runs the tier.
    unsafe {
        match tier {
            Tier::Avx2 => x86::avx2(iters),
            Tier::Avx512 => x86::avx512(iters),
            Tier::Avx512Bf16 => x86::dpbf16(iters),
            Tier::Amx => x86::amx(iters),
            Tier::Scalar => {}
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn run(_: Tier, _: u64) {}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::asm;
    use std::arch::x86_64::*;
    use std::hint::black_box;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(iters: u64) {
        let (b, c) = (_mm256_set1_ps(black_box(0.999)), _mm256_set1_ps(black_box(1e-3)));
        let mut acc = [_mm256_set1_ps(1.0); 12];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, b, c);
            }
        }
        black_box(acc);
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512(iters: u64) {
        let (b, c) = (_mm512_set1_ps(black_box(0.999)), _mm512_set1_ps(black_box(1e-3)));
        let mut acc = [_mm512_set1_ps(1.0); super::ZMM_CHAINS];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, b, c);
            }
        }
        black_box(acc);
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn dpbf16(iters: u64) {
        let x: __m512bh = std::mem::transmute(_mm512_set1_epi16(black_box(0x3f80)));
        let mut acc = [_mm512_set1_ps(1.0); super::ZMM_CHAINS];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_dpbf16_ps(*a, x, x);
            }
        }
        black_box(acc);
    }

    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    pub(super) unsafe fn amx(iters: u64) {
        let mut cfg = TileConfig([0; 64]);
        cfg.0[0] = 1;
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64;
            cfg.0[48 + t] = 16;
        }
        let src = vec![0x3f80u16; 16 * 32];
        asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, readonly));
        asm!(
            "tileloadd tmm4, [{p} + {s}*1]", "tileloadd tmm5, [{p} + {s}*1]",
            "tileloadd tmm6, [{p} + {s}*1]", "tileloadd tmm7, [{p} + {s}*1]",
            "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
            p = in(reg) src.as_ptr(), s = in(reg) 64usize, options(nostack, readonly)
        );
        for _ in 0..iters {
            asm!(
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                options(nostack, nomem)
            );
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}
