//! Which set of compute kernels the networks' products run on, chosen once per process.
//!
//! The crate is built for the baseline of its target (x86-64 without AVX, aarch64 with NEON), so
//! the vector kernels are selected at run time from what the CPU reports:
//!
//! | set | products | needs |
//! |---|---|---|
//! | `avx512` | hand-written AVX-512 tiles (convolutions, packed U-Net/LSTM products, pooling) | AVX-512F + FMA |
//! | `avx2` | hand-written AVX2 tiles, the same sums | AVX2 + FMA |
//! | `portable` | the same loops in plain Rust, vectorised by the compiler for the baseline target | nothing |
//! | `library` | candle's own convolution and the `gemm` crate's products (its AVX-512/AVX2/NEON code) | nothing |
//!
//! `avx512` and `avx2` compute every output as the same in-order fused multiply-add sum, so they
//! give the same bits; so does `portable` where the target has fused multiply-add in its base
//! instruction set (aarch64). On baseline x86-64 (no FMA) `portable` multiplies and adds in two
//! roundings instead, since a fused multiply-add there is a library call per value (forty times
//! slower); its results then differ from the vector kernels' by rounding only. `library` sums in
//! the library's own order.
//!
//! The default is the widest hand-written set the CPU runs, and `library` where there is none
//! (every aarch64 board: candle's GEMM has NEON kernels, our tiles do not). [`KernelSet::force`]
//! overrides it for the whole process (`bench policy --kernels`).

use std::sync::atomic::{AtomicU8, Ordering};

/// A set of compute kernels (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KernelSet {
    /// Hand-written AVX-512F + FMA kernels.
    Avx512,
    /// Hand-written AVX2 + FMA kernels.
    Avx2,
    /// Plain Rust loops, vectorised by the compiler for the baseline target.
    Portable,
    /// candle's convolution and the `gemm` crate's matrix products.
    Library,
}

/// No set forced yet (the default is detected on first use).
const UNSET: u8 = u8::MAX;

/// The set in force, as its index in [`KernelSet::ALL`], or [`UNSET`].
static ACTIVE: AtomicU8 = AtomicU8::new(UNSET);

/// A kernel set the CPU cannot run, or a name that is none.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelSetError {
    /// The CPU lacks the instructions.
    #[error(
        "kernel set `{}` needs {}, which this CPU ({}) does not have; it can run: {}",
        .0.name(), .0.requirement(), cpu_model(), supported_names()
    )]
    Unsupported(KernelSet),
    /// Not one of the names.
    #[error("unknown kernel set `{0}`: use one of avx512, avx2, portable, library")]
    UnknownName(String),
}

impl KernelSet {
    /// Every set, widest first.
    pub const ALL: [KernelSet; 4] = [
        KernelSet::Avx512,
        KernelSet::Avx2,
        KernelSet::Portable,
        KernelSet::Library,
    ];

    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            KernelSet::Avx512 => "avx512",
            KernelSet::Avx2 => "avx2",
            KernelSet::Portable => "portable",
            KernelSet::Library => "library",
        }
    }

    /// What the CPU must have to run the set.
    pub fn requirement(self) -> &'static str {
        match self {
            KernelSet::Avx512 => "x86-64 with AVX-512F and FMA",
            KernelSet::Avx2 => "x86-64 with AVX2 and FMA",
            KernelSet::Portable | KernelSet::Library => "nothing",
        }
    }

    /// The set named `name` (see [`Self::name`]).
    pub fn from_name(name: &str) -> Result<Self, KernelSetError> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| KernelSetError::UnknownName(name.to_owned()))
    }

    /// Whether this CPU runs the set.
    pub fn supported(self) -> bool {
        match self {
            KernelSet::Avx512 => cpu_has_avx512_fma(),
            KernelSet::Avx2 => cpu_has_avx2_fma(),
            KernelSet::Portable | KernelSet::Library => true,
        }
    }

    /// The sets this CPU runs, widest first.
    pub fn supported_sets() -> Vec<KernelSet> {
        Self::ALL.into_iter().filter(|k| k.supported()).collect()
    }

    /// The default for this CPU: the widest hand-written set it runs, else `library`.
    pub fn detect() -> Self {
        if cpu_has_avx512_fma() {
            KernelSet::Avx512
        } else if cpu_has_avx2_fma() {
            KernelSet::Avx2
        } else {
            KernelSet::Library
        }
    }

    /// The set in force: the one forced, else [`Self::detect`]'s.
    #[inline]
    pub fn active() -> Self {
        match ACTIVE.load(Ordering::Relaxed) {
            UNSET => {
                let detected = Self::detect();
                // A concurrent `force` wins over the detection.
                let _ = ACTIVE.compare_exchange(
                    UNSET,
                    detected.index(),
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                );
                Self::ALL[ACTIVE.load(Ordering::Relaxed) as usize]
            }
            i => Self::ALL[i as usize],
        }
    }

    /// Makes this set the one every later product runs on, for the whole process. Refused for
    /// a set the CPU cannot run. Call it before the models run: a product already in flight
    /// finishes on the set it started with.
    pub fn force(self) -> Result<(), KernelSetError> {
        if !self.supported() {
            return Err(KernelSetError::Unsupported(self));
        }
        ACTIVE.store(self.index(), Ordering::Relaxed);
        Ok(())
    }

    /// Forces the set named by the environment variable `var` where it is set (the examples'
    /// `KERNELS=portable`), and returns the set in force either way.
    pub fn force_from_env(var: &str) -> Result<Self, KernelSetError> {
        if let Ok(name) = std::env::var(var) {
            Self::from_name(&name)?.force()?;
        }
        Ok(Self::active())
    }

    /// Whether the set's sums are fused multiply-adds, one rounding per step.
    pub fn fused(self) -> bool {
        match self {
            KernelSet::Avx512 | KernelSet::Avx2 => true,
            KernelSet::Portable => PORTABLE_FUSED,
            // The gemm crate fuses where the CPU has FMA; its order is its own anyway.
            KernelSet::Library => true,
        }
    }

    /// One line for start-up messages and reports: the set, why it runs, and the CPU.
    pub fn describe(self) -> String {
        let how = if ACTIVE.load(Ordering::Relaxed) != UNSET && self != Self::detect() {
            "forced"
        } else {
            "detected"
        };
        format!(
            "kernels {} ({how}; CPU {}, {}; runs {})",
            self.name(),
            cpu_model(),
            cpu_flags(),
            supported_names()
        )
    }

    fn index(self) -> u8 {
        Self::ALL.iter().position(|k| *k == self).expect("in ALL") as u8
    }
}

/// Whether the build target's base instruction set has fused multiply-add (aarch64 does;
/// baseline x86-64 does not), which decides the portable kernels' arithmetic.
pub const PORTABLE_FUSED: bool = cfg!(any(target_arch = "aarch64", target_feature = "fma"));

/// `a·b + c` as the portable kernels compute it: fused where the target has it natively (see
/// [`PORTABLE_FUSED`]), else a multiply and an add.
#[inline(always)]
pub fn portable_madd(a: f32, b: f32, c: f32) -> f32 {
    if PORTABLE_FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Four lanes from `a[at .. at + 4]` (the portable kernels' loads and accumulators).
#[inline(always)]
pub fn lanes4(a: &[f32], at: usize) -> wide::f32x4 {
    wide::f32x4::from([a[at], a[at + 1], a[at + 2], a[at + 3]])
}

/// Writes `lanes` into `out`, four values each, in order ([`lanes4`]'s inverse).
#[inline(always)]
pub fn store_lanes(lanes: &[wide::f32x4], out: &mut [f32]) {
    for (chunk, l) in out.chunks_exact_mut(4).zip(lanes) {
        chunk.copy_from_slice(&l.to_array());
    }
}

/// [`portable_madd`] on four lanes at once: the same rounding in each lane (`wide` fuses
/// exactly where [`PORTABLE_FUSED`] holds: x86-64 with FMA in the base set, and aarch64).
#[inline(always)]
pub fn portable_madd4(a: wide::f32x4, b: wide::f32x4, c: wide::f32x4) -> wide::f32x4 {
    if PORTABLE_FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// `dst = lhs · rhs` on the `gemm` crate's kernels (the library set's products): `dst` is
/// `m × n` and `rhs` `k × n`, both row-major; `lhs` is `m × k` with row stride `lhs_rs` and
/// column stride `lhs_cs` (1 and k for row-major, or a packed block's 1 and 16). On rayon's
/// pool with `threads` > 1.
pub(crate) fn library_product(
    dst: &mut [f32],
    lhs: &[f32],
    lhs_strides: (usize, usize),
    rhs: &[f32],
    (m, n, k): (usize, usize, usize),
    threads: usize,
) {
    super::strided_product::product(
        dst,
        (n, 1),
        false,
        lhs,
        lhs_strides,
        rhs,
        (n, 1),
        (m, n, k),
        threads,
    );
}

/// Whether the CPU runs AVX-512F with FMA.
pub(crate) fn cpu_has_avx512_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the CPU runs AVX2 with FMA.
pub(crate) fn cpu_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The names of the sets this CPU runs, comma-separated.
fn supported_names() -> String {
    KernelSet::supported_sets()
        .iter()
        .map(|k| k.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The CPU's model name as the OS reports it (Linux's `/proc/cpuinfo`), or the architecture.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name") || l.starts_with("Model"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned())
}

/// The vector features the kernels care about, as the CPU reports them (e.g. `avx2 fma`).
pub fn cpu_flags() -> String {
    let mut flags: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        for (name, on) in [
            ("sse4.2", has!("sse4.2")),
            ("avx", has!("avx")),
            ("avx2", has!("avx2")),
            ("fma", has!("fma")),
            ("avx512f", has!("avx512f")),
            ("avx512bw", has!("avx512bw")),
            ("avx512vl", has!("avx512vl")),
        ] {
            if on {
                flags.push(name);
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    flags.push("neon");
    if flags.is_empty() {
        std::env::consts::ARCH.to_owned()
    } else {
        flags.join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for k in KernelSet::ALL {
            assert_eq!(KernelSet::from_name(k.name()), Ok(k));
        }
        let err = KernelSet::from_name("sse9").unwrap_err();
        assert!(
            err.to_string().contains("avx512, avx2, portable, library"),
            "{err}"
        );
    }

    #[test]
    fn the_default_is_supported_and_the_baseline_sets_always_are() {
        assert!(KernelSet::detect().supported());
        assert!(KernelSet::Portable.supported() && KernelSet::Library.supported());
        let supported = KernelSet::supported_sets();
        // Every x86 CPU with AVX-512F and FMA also has AVX2 (x86-64-v4 includes v3).
        if supported.contains(&KernelSet::Avx512) {
            assert!(supported.contains(&KernelSet::Avx2));
        }
        // Which sets this machine's tests can and cannot run (read in CI's log).
        let missing: Vec<_> = KernelSet::ALL
            .into_iter()
            .filter(|k| !k.supported())
            .map(|k| k.name())
            .collect();
        eprintln!(
            "kernel sets tested on this CPU: {}; not runnable here: {}",
            supported_names(),
            if missing.is_empty() {
                "none".to_owned()
            } else {
                missing.join(", ")
            }
        );
    }

    #[test]
    fn an_unsupported_set_is_refused_with_what_it_needs() {
        for k in KernelSet::ALL.into_iter().filter(|k| !k.supported()) {
            let err = k.force().unwrap_err().to_string();
            assert!(
                err.contains(k.requirement()) && err.contains("can run"),
                "{err}"
            );
        }
    }

    #[test]
    fn portable_madd_rounds_as_the_target_does() {
        // (1 + 2⁻¹²)² = 1 + 2⁻¹¹ + 2⁻²⁴: the last term is half an ulp of the product, which
        // one rounding keeps (after the −1) and two lose.
        let a: f32 = 1.0 + 1.0 / 4096.0;
        let fused = a.mul_add(a, -1.0);
        let split = a * a - 1.0;
        assert_ne!(fused.to_bits(), split.to_bits());
        let want = if PORTABLE_FUSED { fused } else { split };
        assert_eq!(portable_madd(a, a, -1.0).to_bits(), want.to_bits());
    }
}
