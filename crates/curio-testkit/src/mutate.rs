//! Seeded, bounded input mutation for the property tests of Curio's file parsers (the legacy
//! PyTorch reader, IDX files, feature files, state files, configs): every parser must return a
//! typed error, never panic and never allocate from an unchecked length, on whatever
//! [`Mutator`] makes of a valid input. The same seed gives the same cases, so a failure is
//! reproducible; `cargo fuzz` targets (see docs/reliability.md) run the same parsers for longer.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Values that break length and offset arithmetic when written over 4 or 8 bytes.
const EXTREMES: [u64; 8] = [
    0,
    1,
    0x7f,
    0xff,
    0x7fff_ffff,
    0xffff_ffff,
    0x7fff_ffff_ffff_ffff,
    u64::MAX,
];

/// Makes variants of a valid input: bit flips, random bytes, extreme integers over 4- and 8-byte
/// windows (length fields), insertions, deletions, duplications and truncations, one to four
/// per case.
#[derive(Debug)]
pub struct Mutator {
    rng: ChaCha8Rng,
}

impl Mutator {
    /// A mutator with its own seed.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// One variant of `base`.
    pub fn mutate(&mut self, base: &[u8]) -> Vec<u8> {
        let mut v = base.to_vec();
        for _ in 0..self.rng.gen_range(1..=4) {
            self.once(&mut v);
        }
        v
    }

    /// Random bytes of a random length up to `max`.
    pub fn noise(&mut self, max: usize) -> Vec<u8> {
        let n = self.rng.gen_range(0..=max);
        (0..n).map(|_| self.rng.gen()).collect()
    }

    fn once(&mut self, v: &mut Vec<u8>) {
        if v.is_empty() {
            v.push(self.rng.gen());
            return;
        }
        let at = self.rng.gen_range(0..v.len());
        match self.rng.gen_range(0..8) {
            0 => v[at] ^= 1 << self.rng.gen_range(0..8),
            1 => v[at] = self.rng.gen(),
            2 | 3 => {
                let x = EXTREMES[self.rng.gen_range(0..EXTREMES.len())];
                let width = if self.rng.gen() { 4 } else { 8 };
                let bytes = if self.rng.gen() {
                    x.to_le_bytes()
                } else {
                    x.to_be_bytes()
                };
                let src = if self.rng.gen() {
                    &bytes[..width]
                } else {
                    &bytes[8 - width..]
                };
                for (k, b) in src.iter().enumerate() {
                    if let Some(slot) = v.get_mut(at + k) {
                        *slot = *b;
                    }
                }
            }
            4 => {
                let extra: Vec<u8> = (0..self.rng.gen_range(1..16))
                    .map(|_| self.rng.gen())
                    .collect();
                v.splice(at..at, extra);
            }
            5 => {
                let end = (at + self.rng.gen_range(1..32)).min(v.len());
                v.drain(at..end);
            }
            6 => {
                let end = (at + self.rng.gen_range(1..64)).min(v.len());
                let piece = v[at..end].to_vec();
                let to = self.rng.gen_range(0..=v.len());
                v.splice(to..to, piece);
            }
            _ => v.truncate(at),
        }
    }
}

/// Run `parse` on `cases` variants of `base` (and `cases / 8` of pure noise), catching panics:
/// returns how many variants were run, or the first case that panicked with its message.
pub fn never_panics<T, E>(
    seed: u64,
    base: &[u8],
    cases: usize,
    parse: impl Fn(&[u8]) -> Result<T, E>,
) -> Result<usize, String> {
    let mut m = Mutator::new(seed);
    for case in 0..cases + cases / 8 {
        let input = if case < cases {
            m.mutate(base)
        } else {
            m.noise(base.len().max(64))
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _ = parse(&input);
        }));
        if let Err(p) = r {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            return Err(format!(
                "seed {seed}, case {case} ({} bytes) panicked: {msg}",
                input.len()
            ));
        }
    }
    Ok(cases + cases / 8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_seeded_and_varied() {
        let base = b"0123456789abcdef0123456789abcdef".to_vec();
        let a: Vec<Vec<u8>> = (0..50)
            .scan(Mutator::new(3), |m, _| Some(m.mutate(&base)))
            .collect();
        let b: Vec<Vec<u8>> = (0..50)
            .scan(Mutator::new(3), |m, _| Some(m.mutate(&base)))
            .collect();
        assert_eq!(a, b);
        assert!(a.iter().filter(|v| **v != base).count() > 40);
        assert!(a.iter().any(|v| v.len() < base.len()) && a.iter().any(|v| v.len() > base.len()));
        // A parser that panics on some input is caught and reported with its case.
        let e = never_panics(1, &base, 100, |b: &[u8]| -> Result<u8, ()> { Ok(b[40]) });
        assert!(e.unwrap_err().contains("seed 1, case"));
        assert_eq!(
            never_panics(1, &base, 100, |b: &[u8]| b.first().copied().ok_or(())),
            Ok(112)
        );
    }
}
