//! Sharing a budget in proportion to sizes (largest remainders), for memory and rehearsal caps.

/// How much of `max` in all each of `sizes` gets: in proportion to its size (largest
/// remainders, ties to the earlier), never more than its size, the sum exactly
/// `min(max, Σ sizes)`. Every non-empty size gets at least one when there are at most `max` of
/// them.
pub fn apportion(sizes: &[usize], max: usize) -> Vec<usize> {
    let total: usize = sizes.iter().sum();
    if total <= max {
        return sizes.to_vec();
    }
    let at_least = usize::from(sizes.iter().filter(|&&n| n > 0).count() <= max);
    let share = |n: usize| max as f64 * n as f64 / total as f64;
    let mut keep: Vec<usize> = sizes
        .iter()
        .map(|&n| (share(n).floor() as usize).clamp(at_least.min(n), n))
        .collect();
    // The minimum of one can overshoot: take back from the largest allocations.
    while keep.iter().sum::<usize>() > max {
        let j = (0..keep.len())
            .max_by_key(|&j| (keep[j], j))
            .expect("sizes");
        keep[j] -= 1;
    }
    // Hand what is left to the largest remainders.
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by(|&a, &b| {
        let r = |j: usize| share(sizes[j]) - keep[j] as f64;
        r(b).total_cmp(&r(a)).then(a.cmp(&b))
    });
    let mut left = max - keep.iter().sum::<usize>();
    while left > 0 {
        let before = left;
        for &j in &order {
            if left > 0 && keep[j] < sizes[j] {
                keep[j] += 1;
                left -= 1;
            }
        }
        if left == before {
            break;
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::apportion;

    #[test]
    fn shares_are_proportional_exact_and_bounded() {
        assert_eq!(apportion(&[30, 10], 20), vec![15, 5]);
        assert_eq!(apportion(&[7, 4, 1], 10), vec![6, 3, 1]);
        assert_eq!(apportion(&[10, 1, 1, 1], 4), vec![1, 1, 1, 1]);
        assert_eq!(apportion(&[2, 3], 10), vec![2, 3]);
        // More sizes than the budget: no minimum, the largest first.
        assert_eq!(apportion(&[5, 1, 1], 2), vec![2, 0, 0]);
        for (sizes, max) in [
            (vec![3, 9, 27, 81], 50),
            (vec![1; 7], 3),
            (vec![0, 5, 5], 7),
        ] {
            let k = apportion(&sizes, max);
            assert_eq!(k.iter().sum::<usize>(), max.min(sizes.iter().sum()));
            assert!(k.iter().zip(&sizes).all(|(k, n)| k <= n));
        }
    }
}
