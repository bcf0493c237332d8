//! How likely a new class still is: the Good–Turing estimate of the unseen classes' share,
//! read from the learner's own answers (the tagged instances of its memory), and the weights
//! that carry past answers over to today's odds.

use curio_core::ClusterMemory;

use crate::Answer;

/// The Good–Turing share of instances of classes not yet seen, from the answers learned
/// before increment `before`, add-one smoothed: `(N1 + 1) / (n + 1)`, where `n` answers were
/// learned (the instances that left clusters tagged with their increment) and `N1` classes were
/// answered exactly once. 1 before any answer; it falls as every class gets a second answer.
pub fn missing_mass(memory: &ClusterMemory, before: u64) -> f64 {
    mass(&answer_times(memory), before)
}

/// Each class's answers: the distinct increments of its tagged clusters, sorted.
fn answer_times(memory: &ClusterMemory) -> Vec<Vec<u64>> {
    memory
        .classes
        .iter()
        .map(|class| {
            let mut times: Vec<u64> = class.clusters.iter().filter_map(|c| c.origin).collect();
            times.sort_unstable();
            times.dedup();
            times
        })
        .collect()
}

/// [`missing_mass`] from [`answer_times`].
fn mass(times: &[Vec<u64>], before: u64) -> f64 {
    let (mut n, mut once) = (0usize, 0usize);
    for t in times {
        let k = t.partition_point(|&x| x < before);
        n += k;
        once += usize::from(k == 1);
    }
    (once as f64 + 1.0) / (n as f64 + 1.0)
}

/// Each answer's weight in [`crate::learned_threshold_weighted`]: a new-class answer counts
/// `m_now / m_then`, a known-class one `(1 - m_now) / (1 - m_then)` (1 where `m_then` is 1), with
/// `m` the [`missing_mass`] now and before the answer's increment. The past answers were drawn
/// when new classes were likelier than now; the weights ask what they would cost at today's odds.
pub fn discovery_weights(memory: &ClusterMemory, answers: &[Answer]) -> Vec<f64> {
    let times = answer_times(memory);
    let now = mass(&times, u64::MAX);
    answers
        .iter()
        .map(|a| {
            let then = mass(&times, a.increment);
            match a.new {
                true => now / then,
                false if then < 1.0 => (1.0 - now) / (1.0 - then),
                false => 1.0,
            }
        })
        .collect()
}
