//! The AVX2 and AVX-512 lanes, and the kernels compiled for them (x86-64 only).

use super::kernels::body;
use super::lanes::Lanes;
use super::two::{two_threads, Shared};
use super::{Batch, Simd, SoftmaxSgd};
use std::arch::x86_64::*;
use std::sync::OnceLock;

pub fn best() -> Simd {
    static BEST: OnceLock<Simd> = OnceLock::new();
    *BEST.get_or_init(|| {
        let avx2 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        if avx2
            && curio_core::kernels::avx512_allowed()
            && std::arch::is_x86_feature_detected!("avx512f")
        {
            Simd::Avx512
        } else if avx2 {
            Simd::Avx2
        } else {
            Simd::Portable
        }
    })
}

/// The 8-lane sum in the portable order: halves, then pairs, then the last two.
#[inline(always)]
unsafe fn sum8(v: __m256) -> f32 {
    let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let q = _mm_add_ps(h, _mm_movehl_ps(h, h));
    _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps::<1>(q, q)))
}

/// Eight lanes in one AVX register, fused multiply-add. Only built inside [`run_avx2`].
#[derive(Clone, Copy)]
struct Avx(__m256);

impl Lanes for Avx {
    const N: usize = 8;
    #[inline(always)]
    fn zero() -> Self {
        // SAFETY (all methods): only called from `run_avx2`, which requires AVX2 and FMA.
        Avx(unsafe { _mm256_setzero_ps() })
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Avx(unsafe { _mm256_set1_ps(v) })
    }
    #[inline(always)]
    unsafe fn load(x: &[f32], o: usize) -> Self {
        debug_assert!(o + Self::N <= x.len());
        Avx(_mm256_loadu_ps(x.as_ptr().add(o)))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Avx(unsafe { _mm256_fmadd_ps(a.0, b.0, c.0) })
    }
    #[inline(always)]
    fn sum(self) -> f32 {
        unsafe { sum8(self.0) }
    }
    #[inline(always)]
    unsafe fn store(self, x: &mut [f32], o: usize) {
        debug_assert!(o + Self::N <= x.len());
        _mm256_storeu_ps(x.as_mut_ptr().add(o), self.0)
    }
}

/// Sixteen lanes in one AVX-512 register. Only built inside [`run_avx512`].
#[derive(Clone, Copy)]
struct Avx512(__m512);

impl Lanes for Avx512 {
    const N: usize = 16;
    #[inline(always)]
    fn zero() -> Self {
        // SAFETY (all methods): only called from `run_avx512`, which requires AVX-512F.
        Avx512(unsafe { _mm512_setzero_ps() })
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Avx512(unsafe { _mm512_set1_ps(v) })
    }
    #[inline(always)]
    unsafe fn load(x: &[f32], o: usize) -> Self {
        debug_assert!(o + Self::N <= x.len());
        Avx512(_mm512_loadu_ps(x.as_ptr().add(o)))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Avx512(unsafe { _mm512_fmadd_ps(a.0, b.0, c.0) })
    }
    #[inline(always)]
    fn sum(self) -> f32 {
        // Lanes i and i + 8 first, then the 8-lane order.
        unsafe {
            let lo = _mm512_castps512_ps256(self.0);
            let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(self.0)));
            sum8(_mm256_add_ps(lo, hi))
        }
    }
    #[inline(always)]
    unsafe fn store(self, x: &mut [f32], o: usize) {
        debug_assert!(o + Self::N <= x.len());
        _mm512_storeu_ps(x.as_mut_ptr().add(o), self.0)
    }
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn run_avx2(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
    body::<Avx>(m, batch, update)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub unsafe fn run_avx512(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
    body::<Avx512>(m, batch, update)
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn pass_avx2(shared: &Shared<'_>, t: usize) {
    two_threads::<Avx>(shared, t)
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub unsafe fn pass_avx512(shared: &Shared<'_>, t: usize) {
    two_threads::<Avx512>(shared, t)
}
