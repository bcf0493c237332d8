//! Registers of 8 (AVX2) or 16 (AVX-512) f32 lanes for the depthwise kernels and the bias pass.
//! Their methods are only called from functions that enable the instructions (`interior_avx2`,
//! `interior_avx512`, `border_avx2`, `border_avx512`, `bias_act_avx2`, `bias_act_avx512`), into
//! which they are inlined.

use crate::layers::Act;
use std::arch::x86_64::*;

pub trait Lanes: Copy {
    const N: usize;
    /// # Safety
    /// `N` values readable at `p`, and the CPU has the instructions.
    unsafe fn load(p: *const f32) -> Self;
    /// # Safety
    /// `N` values writable at `p`, and the CPU has the instructions.
    unsafe fn store(self, p: *mut f32);
    /// `a * b + c`, fused.
    /// # Safety
    /// The CPU has the instructions.
    unsafe fn madd(a: Self, b: Self, c: Self) -> Self;
    /// # Safety
    /// The CPU has the instructions.
    unsafe fn activate(self, act: Act) -> Self;
    /// `a + b`.
    /// # Safety
    /// The CPU has the instructions.
    unsafe fn add(a: Self, b: Self) -> Self;
    /// What the scalar `activate` gives, bit for bit, for `None` and `Relu6` (`-0.0` and
    /// NaN pass through as in `f32::clamp`: the comparisons return their second operand).
    /// # Safety
    /// The CPU has the instructions; `act` is not `Relu`.
    unsafe fn clamp_as_scalar(self, act: Act) -> Self;
}

#[derive(Clone, Copy)]
pub struct Avx(__m256);

impl Lanes for Avx {
    const N: usize = 8;
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Avx(_mm256_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm256_storeu_ps(p, self.0)
    }
    #[inline(always)]
    unsafe fn madd(a: Self, b: Self, c: Self) -> Self {
        Avx(_mm256_fmadd_ps(a.0, b.0, c.0))
    }
    #[inline(always)]
    unsafe fn activate(self, act: Act) -> Self {
        let zero = _mm256_setzero_ps();
        Avx(match act {
            Act::None => self.0,
            Act::Relu6 => _mm256_min_ps(_mm256_max_ps(self.0, zero), _mm256_set1_ps(6.0)),
            Act::Relu => _mm256_max_ps(self.0, zero),
        })
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        Avx(_mm256_add_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn clamp_as_scalar(self, act: Act) -> Self {
        match act {
            Act::Relu6 => Avx(_mm256_min_ps(
                _mm256_set1_ps(6.0),
                _mm256_max_ps(_mm256_setzero_ps(), self.0),
            )),
            _ => self,
        }
    }
}

#[derive(Clone, Copy)]
pub struct Avx512(__m512);

impl Lanes for Avx512 {
    const N: usize = 16;
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Avx512(_mm512_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm512_storeu_ps(p, self.0)
    }
    #[inline(always)]
    unsafe fn madd(a: Self, b: Self, c: Self) -> Self {
        Avx512(_mm512_fmadd_ps(a.0, b.0, c.0))
    }
    #[inline(always)]
    unsafe fn activate(self, act: Act) -> Self {
        let zero = _mm512_setzero_ps();
        Avx512(match act {
            Act::None => self.0,
            Act::Relu6 => _mm512_min_ps(_mm512_max_ps(self.0, zero), _mm512_set1_ps(6.0)),
            Act::Relu => _mm512_max_ps(self.0, zero),
        })
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        Avx512(_mm512_add_ps(a.0, b.0))
    }
    #[inline(always)]
    unsafe fn clamp_as_scalar(self, act: Act) -> Self {
        match act {
            Act::Relu6 => Avx512(_mm512_min_ps(
                _mm512_set1_ps(6.0),
                _mm512_max_ps(_mm512_setzero_ps(), self.0),
            )),
            _ => self,
        }
    }
}
