//! Class-incremental MNIST (issue 2): 5 increments of 2 digits, Agg-Var + diagonal-Gaussian
//! rehearsal + the linear head, against joint training and against no rehearsal.

use curio_classifier::{HeadStep, LinearHeadParams};
use curio_cluster::AggVarParams;
use curio_core::{seeded_rng, Checked, Classifier, ClusterMemory, TrainingSet};
use curio_data::mnist::Split;
use curio_learner::{Labeled, Learner};
use curio_rehearsal::{GaussianParams, NoRehearsalParams};
use curio_tests::{mnist, Digits};

const THRESHOLD: f64 = 5.0;

fn run(train: &Digits, test: &Digits, rehearse: bool, seed: u64) -> (f64, Vec<usize>) {
    run_with(train, test, rehearse, seed, LinearHeadParams::default())
}

fn run_with(
    train: &Digits,
    test: &Digits,
    rehearse: bool,
    seed: u64,
    head: LinearHeadParams,
) -> (f64, Vec<usize>) {
    let rehearsal: Box<dyn curio_core::RehearsalGenerator> = if rehearse {
        Box::new(GaussianParams::default().check().unwrap())
    } else {
        Box::new(NoRehearsalParams::default().check().unwrap())
    };
    let mut learner = Learner::new(
        Box::new(
            AggVarParams {
                threshold: THRESHOLD,
            }
            .check()
            .unwrap(),
        ),
        rehearsal,
        Box::new(head.check().unwrap()),
    );
    let mut rng = seeded_rng(seed, 0);
    for inc in 0..5 {
        let pair = [2 * inc, 2 * inc + 1];
        let parts: Vec<Digits> = pair.iter().map(|&d| train.only(&[d])).collect();
        let batch: Vec<Labeled> = parts
            .iter()
            .zip(pair)
            .map(|(p, d)| Labeled {
                features: p.x.view(),
                label: d,
            })
            .collect();
        learner.learn_increment(&batch, &mut rng).unwrap();
    }
    let seen = test.only(&learner.labels());
    let pred = learner.predict(seen.x.view()).unwrap();
    let acc = pred.iter().zip(&seen.y).filter(|(a, b)| a == b).count() as f64 / seen.y.len() as f64;
    (acc, pred)
}

fn data() -> Option<(Digits, Digits)> {
    Some((mnist(Split::Train, Some(1000))?, mnist(Split::Test, None)?))
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn rehearsal_keeps_old_digits_and_no_rehearsal_forgets_them() {
    let Some((train, test)) = data() else { return };
    let mut head = LinearHeadParams::default().check().unwrap();
    let set = TrainingSet {
        x: train.x.clone(),
        y: train.y.clone(),
        n_classes: 10,
    };
    head.fit(&set, &ClusterMemory::default(), &mut seeded_rng(1, 0))
        .unwrap();
    let p = head.predict_proba(test.x.view()).unwrap();
    let joint = p
        .rows()
        .into_iter()
        .zip(&test.y)
        .filter(|(r, &y)| {
            r.iter()
                .enumerate()
                .max_by(|a, b| a.1.partial_cmp(b.1).unwrap())
                .unwrap()
                .0
                == y
        })
        .count() as f64
        / test.y.len() as f64;
    let (with, _) = run(&train, &test, true, 1);
    let (without, _) = run(&train, &test, false, 1);
    println!("joint {joint:.4}  agg-var+gaussian {with:.4}  no rehearsal {without:.4}");
    assert!(joint > 0.85, "joint head is too weak: {joint}");
    assert!(
        with >= 0.95 * joint,
        "rehearsal {with} < 0.95 x joint {joint}"
    );
    assert!(without <= 0.3, "no rehearsal {without} should forget");
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn same_seed_gives_identical_predictions() {
    let Some((train, test)) = data() else { return };
    let (a, pa) = run(&train, &test, true, 9);
    let (b, pb) = run(&train, &test, true, 9);
    assert_eq!(pa, pb);
    assert_eq!(a.to_bits(), b.to_bits());
}

/// The fused training step against the step as first written, on the whole scenario: the
/// summation order differs, so single predictions may too, but accuracy stays within 0.005.
#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn the_fused_head_step_keeps_the_scenario_accuracy_within_0_005() {
    let Some((train, test)) = data() else { return };
    for seed in [1, 2, 3] {
        let (fused, _) = run(&train, &test, true, seed);
        let reference = LinearHeadParams {
            step: HeadStep::Reference,
            ..Default::default()
        };
        let (old, _) = run_with(&train, &test, true, seed, reference);
        println!("seed {seed}: fused {fused:.4}, reference {old:.4}");
        assert!(
            (fused - old).abs() <= 0.005,
            "seed {seed}: fused {fused} vs reference {old}"
        );
    }
}
