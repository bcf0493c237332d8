//! The answers the learner received, read back from its memory, for a gate that learns its
//! threshold from them.

use curio_core::{Cluster, ClusterMemory};

use crate::{Aggregate, Exclude, NoveltyModel, NoveltyParams};

/// One answer the learner received, as its memory records it: the instance learned at
/// `increment`, its novelty then, and whether the person named a class not yet known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    /// The increment (1-based) that learned the instance.
    pub increment: u64,
    /// Its novelty against the memory as it was before that increment, over the gate's
    /// threshold then (the `scale` of [`answers`]): above 1 means that gate would have fired.
    pub score: f64,
    /// Its class had no cluster from an earlier increment: the answer was a new class.
    pub new: bool,
}

/// The answers read back from `memory`, oldest first. An increment's instance is the clusters
/// it created (`Cluster::origin`; one whose every view joined older clusters leaves no trace);
/// it is scored, as a candidate would have been, by a model fitted to the clusters created
/// before it (untagged clusters count as older), and divided by `scale` of that model (a gate's
/// threshold then), so that answers from a small early memory and a large later one compare.
/// Those clusters hold the points later instances added to them too, so the memory "before"
/// is approximate. Increments whose model gives no scale are left out.
///
/// The cost is bounded two ways: only the latest `last` increments are read, and only as many
/// of those, newest first, as fit `budget` clusters over all their models (at least one). The
/// increments' models are fitted in parallel (rayon) and their answers kept in order, so the
/// result does not depend on the threads.
pub fn answers(
    memory: &ClusterMemory,
    params: &NoveltyParams,
    scale: &(dyn Fn(&NoveltyModel) -> Option<f64> + Sync),
    last: usize,
    budget: usize,
) -> Vec<Answer> {
    let mut origins: Vec<u64> = memory
        .iter_clusters()
        .filter_map(|(_, c)| c.origin)
        .collect();
    origins.sort_unstable();
    let untagged = memory.n_clusters() - origins.len();
    let mut times = origins.clone();
    times.dedup();
    let mut times = times.split_off(times.len().saturating_sub(last));
    // Newest first, while the models' clusters fit the budget.
    let mut spent = 0;
    let mut keep = 0;
    for &t in times.iter().rev() {
        spent += untagged + origins.partition_point(|&o| o < t);
        if keep > 0 && spent > budget {
            break;
        }
        keep += 1;
    }
    let times = times.split_off(times.len() - keep);
    use rayon::prelude::*;
    times
        .par_iter()
        .map(|&t| answers_of(memory, params, scale, t))
        .collect::<Vec<_>>()
        .concat()
}

/// The answers of increment `t` (see [`answers`]).
fn answers_of(
    memory: &ClusterMemory,
    params: &NoveltyParams,
    scale: &(dyn Fn(&NoveltyModel) -> Option<f64> + Sync),
    t: u64,
) -> Vec<Answer> {
    let mut out = Vec::new();
    // The clusters made before t (untagged ones count as older).
    let before = |c: &Cluster| c.origin.is_none_or(|o| o < t);
    let Some(model) = NoveltyModel::fit_where(memory, params, &before) else {
        return out;
    };
    let Some(unit_scale) = scale(&model).filter(|s| *s > 0.0 && s.is_finite()) else {
        return out;
    };
    for class in &memory.classes {
        let unit: Vec<&Cluster> = class
            .clusters
            .iter()
            .filter(|c| c.origin == Some(t))
            .collect();
        if unit.is_empty() {
            continue;
        }
        let new = class
            .clusters
            .iter()
            .all(|c| c.origin.is_some_and(|o| o >= t));
        let score_of = |cs: &[&Cluster]| {
            let n: f64 = cs.iter().map(|c| c.count as f64).sum();
            let mean: Vec<f64> = (0..memory.dim)
                .map(|k| cs.iter().map(|c| c.count as f64 * c.mean[k]).sum::<f64>() / n)
                .collect();
            model.score(&model.point(&mean), Exclude::Nothing)
        };
        let score = match params.aggregate {
            Aggregate::MeanVector => score_of(&unit),
            Aggregate::Min => unit.iter().filter_map(|c| score_of(&[c])).reduce(f64::min),
        };
        if let Some(score) = score {
            out.push(Answer {
                increment: t,
                score: score / unit_scale,
                new,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn reading_the_answers_keeps_to_its_budget_newest_first() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        // Two classes of six instances each, one cluster per instance, increments 1..=12.
        let modes: Vec<(f32, f32)> = (0..6).map(|i| (0.0, 2.0 * i as f32)).collect();
        let far: Vec<(f32, f32)> = (0..6).map(|i| (30.0, 2.0 * i as f32)).collect();
        let mut mem = memory_at(&mut rng, 4, &[&modes, &far]);
        for (j, class) in mem.classes.iter_mut().enumerate() {
            for (i, c) in class.clusters.iter_mut().enumerate() {
                c.origin = Some((2 * i + j + 1) as u64);
            }
        }
        let p = NoveltyParams::default();
        let one = |_: &NoveltyModel| Some(1.0);
        let incs = |a: Vec<Answer>| a.iter().map(|a| a.increment).collect::<Vec<_>>();
        // Increment 1 has nothing before it; every later one is read.
        assert_eq!(
            incs(answers(&mem, &p, &one, 50, usize::MAX)),
            (2..=12).collect::<Vec<_>>()
        );
        assert_eq!(
            incs(answers(&mem, &p, &one, 3, usize::MAX)),
            vec![10, 11, 12]
        );
        // Increment t's model holds t - 1 clusters: 11 + 10 + 9 = 30 fit a budget of 30.
        assert_eq!(incs(answers(&mem, &p, &one, 50, 30)), vec![10, 11, 12]);
        assert_eq!(incs(answers(&mem, &p, &one, 50, 29)), vec![11, 12]);
        // The newest is read even when its model alone is over the budget.
        assert_eq!(incs(answers(&mem, &p, &one, 50, 1)), vec![12]);
        // The models are fitted in parallel: on one thread or four, the same answers, bit for
        // bit, in the same order.
        let gate = GateParams::default();
        let scale = |m: &NoveltyModel| gate.threshold(&m.references(gate.reference, 64));
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| answers(&mem, &p, &scale, 50, usize::MAX))
        };
        let (one_thread, four) = (on(1), on(4));
        // Before increments 2 and 3 no class has two instances: their models give no threshold.
        assert_eq!((one_thread.len(), four.len()), (9, 9));
        for (a, b) in one_thread.iter().zip(&four) {
            assert_eq!(
                (a.increment, a.score.to_bits(), a.new),
                (b.increment, b.score.to_bits(), b.new)
            );
        }
    }
}
