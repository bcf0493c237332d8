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

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;

    #[test]
    fn the_discovery_prior_follows_the_classes_answered_once() {
        // Class 0 answered at 1, 3 and 4 (twice in increment 4's clusters), class 1 at 2.
        let mem = answered(&[&[1, 3, 4, 4], &[2]]);
        assert_eq!(missing_mass(&mem, 1), 1.0, "nothing answered yet");
        assert_eq!(missing_mass(&mem, 2), (1.0 + 1.0) / (1.0 + 1.0));
        assert_eq!(missing_mass(&mem, 3), (2.0 + 1.0) / (2.0 + 1.0));
        assert_eq!(missing_mass(&mem, 4), (1.0 + 1.0) / (3.0 + 1.0));
        assert_eq!(missing_mass(&mem, u64::MAX), (1.0 + 1.0) / (4.0 + 1.0));
        // Every class answered twice: new classes have grown rare.
        let late = answered(&[&[1, 3, 5], &[2, 4, 6], &[7, 8]]);
        assert_eq!(missing_mass(&late, u64::MAX), 1.0 / 9.0);
        // A class missed early (a new one scored under the threshold at increment 2) and five
        // known-class answers over it since: unweighted, the miss holds the threshold down at
        // the prior; at today's odds it weighs 1/9 and the threshold rises past the firings.
        let mut history = vec![answer(2, 0.9, true)];
        for (t, s) in [(3, 1.1), (4, 1.2), (5, 1.3), (6, 1.4), (7, 1.5)] {
            history.push(answer(t, s, false));
        }
        let w = discovery_weights(&late, &history);
        assert_eq!(
            w[0],
            (1.0 / 9.0) / 1.0,
            "the miss came when one class was known"
        );
        assert!(w[1..].iter().all(|&w| w >= 1.0), "{w:?}");
        let plain = learned_threshold(1.0, &history, 6.0);
        let weighted = learned_threshold_weighted(1.0, &history, &w, 6.0);
        assert!(plain < 0.9 + 1e-9, "{plain}");
        assert!(weighted >= 1.5, "none of the five would fire: {weighted}");
        // With every weight 1 the weighted rule is the plain one, to the bit.
        let ones = vec![1.0; history.len()];
        assert_eq!(
            learned_threshold_weighted(1.0, &history, &ones, 6.0).to_bits(),
            plain.to_bits()
        );
    }
}
