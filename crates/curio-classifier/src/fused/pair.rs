//! A barrier for exactly two threads that spin briefly and then yield, so that two threads on
//! two idle cores meet within a fraction of a microsecond and an oversubscribed machine still
//! makes progress. (Sleeping instead of yielding was slower: a sleeper wakes 50 µs or more
//! late, and its partner then waits for it at the next barrier.)

use std::sync::atomic::{AtomicU32, Ordering};

/// Spins before each `yield_now` while the other thread has not arrived.
const SPINS: u32 = 1 << 12;

/// Two threads call [`Barrier::wait`]; neither returns until both have called it. What one
/// thread wrote before its `wait` is visible to the other after its own.
#[derive(Debug, Default)]
pub(crate) struct Barrier {
    arrived: AtomicU32,
    generation: AtomicU32,
}

impl Barrier {
    pub(crate) fn wait(&self) {
        let generation = self.generation.load(Ordering::Acquire);
        if self.arrived.fetch_add(1, Ordering::AcqRel) == 1 {
            // The second to arrive: the first waits for the generation to move, so it cannot
            // arrive again before `arrived` is reset.
            self.arrived.store(0, Ordering::Relaxed);
            self.generation
                .store(generation.wrapping_add(1), Ordering::Release);
            return;
        }
        let mut spins = 0;
        while self.generation.load(Ordering::Acquire) == generation {
            if spins < SPINS {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Barrier;
    use std::sync::atomic::{AtomicU64, Ordering};

    #[test]
    fn neither_thread_passes_a_round_before_the_other_has_finished_the_last() {
        let barrier = Barrier::default();
        let slots = [AtomicU64::new(0), AtomicU64::new(0)];
        let rounds = 20_000u64;
        std::thread::scope(|s| {
            for t in 0..2 {
                let (barrier, slots) = (&barrier, &slots);
                s.spawn(move || {
                    for round in 1..=rounds {
                        slots[t].store(round, Ordering::Relaxed);
                        barrier.wait();
                        // Both wrote this round before either got here.
                        assert_eq!(slots[1 - t].load(Ordering::Relaxed), round);
                        barrier.wait();
                    }
                });
            }
        });
    }
}
