//! Which CPU kernels a process runs. Curio's own SIMD kernels (the fused head step, the
//! backbone's depthwise convolutions) take the widest the CPU has, unless `CURIO_KERNELS=portable`
//! forces the portable ones; candle's matrix products follow the CPU's features regardless.
//! Kernels differ in their last bits, so runs are bit-identical only between processes with
//! the same [`describe`]: every run records it.

use std::sync::OnceLock;

/// The environment variable: `native` (the default) or `portable`.
pub const VAR: &str = "CURIO_KERNELS";

/// The setting of [`VAR`], checked: unset or empty is `native`.
pub fn setting() -> Result<Setting, String> {
    match std::env::var(VAR).unwrap_or_default().trim() {
        "" | "native" => Ok(Setting::Native),
        "portable" => Ok(Setting::Portable),
        other => Err(format!(
            "{VAR} = {other:?}: expected `native` (the widest kernels this CPU has) or `portable`"
        )),
    }
}

/// What [`VAR`] asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The widest kernels the CPU has.
    Native,
    /// Curio's portable kernels.
    Portable,
}

/// True when Curio's own kernels must be the portable ones (read once per process; a value
/// [`setting`] refuses counts as `native`, and the command line refuses it before any work).
pub fn portable() -> bool {
    static P: OnceLock<bool> = OnceLock::new();
    *P.get_or_init(|| setting() == Ok(Setting::Portable))
}

/// The kernels this process runs: the CPU features the SIMD paths dispatch on, and whether
/// Curio's own are forced portable, e.g. `x86_64 avx512f avx2 fma` or
/// `x86_64 avx2 fma, curio portable`.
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
    if portable() {
        s.push_str(", curio portable");
    }
    s
}
