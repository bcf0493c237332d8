//! Which CPU kernels a process runs. Curio's own SIMD kernels (the fused head step, the
//! backbone's depthwise convolutions and bias pass) take the widest the CPU has, unless
//! `CURIO_KERNELS=portable` forces the portable ones or `CURIO_KERNELS=avx2` caps them at AVX2
//! (to run an AVX2 machine's paths on an AVX-512 one); candle's and gemm's matrix products
//! follow the CPU's features regardless.
//! Kernels differ in their last bits, so runs are bit-identical only between processes with
//! the same [`describe`]: every run records it.

use std::sync::OnceLock;

/// The environment variable: `native` (the default), `avx2` or `portable`.
pub const VAR: &str = "CURIO_KERNELS";

/// The setting of [`VAR`], checked: unset or empty is `native`.
pub fn setting() -> Result<Setting, String> {
    match std::env::var(VAR).unwrap_or_default().trim() {
        "" | "native" => Ok(Setting::Native),
        "avx2" => Ok(Setting::Avx2),
        "portable" => Ok(Setting::Portable),
        other => Err(format!(
            "{VAR} = {other:?}: expected `native` (the widest kernels this CPU has), `avx2` (at \
             most AVX2) or `portable`"
        )),
    }
}

/// What [`VAR`] asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The widest kernels the CPU has.
    Native,
    /// At most AVX2 and FMA, even where the CPU has AVX-512.
    Avx2,
    /// Curio's portable kernels.
    Portable,
}

/// [`setting`], read once per process; a value it refuses counts as `native` (the command line
/// refuses it before any work).
fn current() -> Setting {
    static S: OnceLock<Setting> = OnceLock::new();
    *S.get_or_init(|| setting().unwrap_or(Setting::Native))
}

/// True when Curio's own kernels must be the portable ones.
pub fn portable() -> bool {
    current() == Setting::Portable
}

/// True when Curio's own kernels may use AVX-512 (where the CPU has it): not under `avx2` or
/// `portable`.
pub fn avx512_allowed() -> bool {
    current() == Setting::Native
}

/// The kernels this process runs: the CPU features the SIMD paths dispatch on, and whether
/// Curio's own are capped or forced portable, e.g. `x86_64 avx512f avx2 fma`,
/// `x86_64 avx512f avx2 fma, curio avx2` or `x86_64 avx2 fma, curio portable`.
pub fn describe() -> String {
    let mut s = std::env::consts::ARCH.to_string();
    #[cfg(target_arch = "x86_64")]
    {
        for (name, has) in [
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
        ] {
            if has {
                s.push(' ');
                s.push_str(name);
            }
        }
    }
    match current() {
        Setting::Native => {}
        Setting::Avx2 => s.push_str(", curio avx2"),
        Setting::Portable => s.push_str(", curio portable"),
    }
    s
}
