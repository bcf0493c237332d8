//! The block operations the kernels are written in, and their portable implementation.

/// The block operations the kernels are written in: `N` f32 lanes (`N` divides [`LANES`](super::LANES)).
pub(super) trait Lanes: Copy {
    const N: usize;
    fn zero() -> Self;
    fn splat(v: f32) -> Self;
    /// Reads `N` values from `x[o..]`.
    /// # Safety
    /// `o + N <= x.len()`, and the CPU has the instructions of the implementation.
    unsafe fn load(x: &[f32], o: usize) -> Self;
    /// `a * b + c`, lane by lane.
    fn madd(a: Self, b: Self, c: Self) -> Self;
    /// Writes the `N` values to `x[o..]`.
    /// # Safety
    /// `o + N <= x.len()`, and the CPU has the instructions of the implementation.
    unsafe fn store(self, x: &mut [f32], o: usize);
    /// The lanes' sum in a fixed order: `((v0 + v4) + (v2 + v6)) + ((v1 + v5) + (v3 + v7))`.
    fn sum(self) -> f32;
}

/// Lanes of the portable blocks.
pub(super) const PORTABLE: usize = 8;

/// The portable blocks: plain arrays, a separate multiply and add.
#[derive(Clone, Copy)]
pub(super) struct Portable([f32; PORTABLE]);

impl Lanes for Portable {
    const N: usize = PORTABLE;
    #[inline(always)]
    fn zero() -> Self {
        Portable([0.0; PORTABLE])
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Portable([v; PORTABLE])
    }
    #[inline(always)]
    unsafe fn load(x: &[f32], o: usize) -> Self {
        Portable(x[o..o + PORTABLE].try_into().expect("a block"))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Portable(std::array::from_fn(|l| a.0[l] * b.0[l] + c.0[l]))
    }
    #[inline(always)]
    unsafe fn store(self, x: &mut [f32], o: usize) {
        x[o..o + PORTABLE].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn sum(self) -> f32 {
        let v = self.0;
        ((v[0] + v[4]) + (v[2] + v[6])) + ((v[1] + v[5]) + (v[3] + v[7]))
    }
}
