//! The CPU's kernel tiers, best first, detected once at run time (the build targets baseline
//! x86-64): AMX-BF16 tiles, AVX512-BF16 dot products, AVX-512F, AVX2 + FMA, and plain Rust.
//! `VLA_SERVE_TIER` caps the choice (to measure a lower tier, or to step around a faulty one).

use std::sync::OnceLock;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Tier {
    /// Plain Rust loops (any CPU).
    Scalar,
    Avx2,
    Avx512,
    Avx512Bf16,
    /// AMX-BF16 tiles (Intel Xeon 4th generation and later), with Linux's tile-data permission.
    Amx,
}

impl Tier {
    pub const ALL: [Tier; 5] = [Tier::Amx, Tier::Avx512Bf16, Tier::Avx512, Tier::Avx2, Tier::Scalar];

    pub fn name(self) -> &'static str {
        match self {
            Tier::Scalar => "scalar",
            Tier::Avx2 => "avx2",
            Tier::Avx512 => "avx512",
            Tier::Avx512Bf16 => "avx512-bf16",
            Tier::Amx => "amx-bf16",
        }
    }

    pub fn parse(s: &str) -> Option<Tier> {
        Tier::ALL.into_iter().find(|t| t.name() == s)
    }

    /// Whether this CPU (and, for AMX, the kernel) runs the tier.
    pub fn available(self) -> bool {
        static HAVE: OnceLock<[bool; 5]> = OnceLock::new();
        HAVE.get_or_init(|| Tier::ALL.map(detect))[Tier::ALL.iter().position(|t| *t == self).unwrap_or(4)]
    }

    /// The best available tier at or below `VLA_SERVE_TIER` (when set and known).
    pub fn chosen() -> Tier {
        static CHOSEN: OnceLock<Tier> = OnceLock::new();
        *CHOSEN.get_or_init(|| {
            let cap = std::env::var("VLA_SERVE_TIER").ok().and_then(|v| Tier::parse(&v)).unwrap_or(Tier::Amx);
            let tier = Tier::ALL.into_iter().find(|t| *t <= cap && t.available()).unwrap_or(Tier::Scalar);
            tracing::debug!(tier = tier.name(), "CPU kernel tier");
            tier
        })
    }

    /// Whether products on this tier round both operands to bf16 in hardware (the rest
    /// expand the bf16 values to f32, which gives the same products).
    pub fn is_bf16_native(self) -> bool {
        matches!(self, Tier::Amx | Tier::Avx512Bf16)
    }
}

#[cfg(target_arch = "x86_64")]
fn detect(t: Tier) -> bool {
    use std::arch::is_x86_feature_detected as has;
    match t {
        Tier::Scalar => true,
        Tier::Avx2 => has!("avx2") && has!("fma"),
        Tier::Avx512 => has!("avx512f") && has!("avx512bw"),
        Tier::Avx512Bf16 => has!("avx512f") && has!("avx512bw") && has!("avx512bf16"),
        Tier::Amx => amx_bf16_cpuid() && has!("avx512f") && has!("avx512bw") && amx_permitted(),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect(t: Tier) -> bool {
    t == Tier::Scalar
}

/// CPUID leaf 7: AMX-BF16 (EDX bit 22) and AMX-TILE (bit 24), and the OS saving tile state
/// (XCR0 bits 17 and 18).
#[cfg(target_arch = "x86_64")]
fn amx_bf16_cpuid() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    // Leaf 7 is read only when the maximum leaf has it.
    let leaf7 = __cpuid(0).eax >= 7 && (__cpuid_count(7, 0).edx & (1 << 22 | 1 << 24)) == (1 << 22 | 1 << 24);
    // SAFETY: XGETBV is available when CPUID.1:ECX.OSXSAVE (bit 27) is set, checked first.
    leaf7 && (__cpuid(1).ecx & (1 << 27)) != 0 && unsafe { std::arch::x86_64::_xgetbv(0) & (3 << 17) } == (3 << 17)
}

/// Asks Linux for the AMX tile-data permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`, once per
/// process, for all its threads): without it the first tile instruction faults. A kernel
/// older than 5.16 or a sandbox may refuse; the next tier serves then.
#[cfg(target_arch = "x86_64")]
fn amx_permitted() -> bool {
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a syscall with two integer arguments; it changes only this process's permissions.
    let ok = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) } == 0;
    if !ok {
        tracing::warn!("the CPU has AMX but Linux refused the tile-data permission: bf16 products run on the next tier");
    }
    ok
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiers_parse_by_name_and_the_chosen_one_is_available() {
        for t in Tier::ALL {
            assert_eq!(Tier::parse(t.name()), Some(t));
        }
        assert_eq!(Tier::parse("sse"), None);
        assert!(Tier::chosen().available());
        assert!(Tier::Scalar.available());
        // Each tier implies the ones below it (bar plain Rust, always there).
        let have: Vec<Tier> = Tier::ALL.into_iter().filter(|t| t.available()).collect();
        println!("tiers on this CPU: {:?}", have.iter().map(|t| t.name()).collect::<Vec<_>>());
        if Tier::Avx512Bf16.available() {
            assert!(Tier::Avx512.available());
        }
        if Tier::Avx512.available() {
            assert!(Tier::Avx2.available());
        }
    }
}
