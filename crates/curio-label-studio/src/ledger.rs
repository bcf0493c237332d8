//! What was learned from which annotation, kept in the learner's state file so that every
//! annotation is learned once, across repeated deliveries and restarts.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::messages::{Annotation, Answer};

/// One annotation as it was taken.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Entry {
    /// Its task.
    pub task: u64,
    /// The class learned from it; `None` for a skip (nothing learned).
    pub label: Option<String>,
}

/// Every annotation taken, by id.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ledger {
    /// Annotation id → what was taken from it.
    pub annotations: BTreeMap<u64, Entry>,
}

/// What to do with an annotation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Learn the task as this class, then [`Ledger::record`] it.
    Learn(String),
    /// Record a skip; nothing is learned.
    Skip,
    /// Nothing changes: a repeated delivery, or an update that keeps what was taken.
    Unchanged,
    /// Refused, with the reason (nothing changes).
    Refuse(String),
}

impl Ledger {
    /// The annotation that taught `task` a class, if one did.
    pub fn learned_task(&self, task: u64) -> Option<(u64, &str)> {
        self.annotations.iter().find_map(|(&id, e)| {
            (e.task == task)
                .then_some(())
                .and(e.label.as_deref().map(|l| (id, l)))
        })
    }

    /// Decide what `a` changes. CBCL-PR cannot unlearn, so an update that changes a learned
    /// label (or skips a learned task) is refused; a task is learned from one annotation only.
    pub fn decide(&self, a: &Annotation) -> Decision {
        let before = self.annotations.get(&a.id);
        match (&a.answer, before.and_then(|e| e.label.as_deref())) {
            (Answer::NoChoice, _) => Decision::Refuse(format!(
                "annotation {} of task {} has no choice in Curio's <Choices>: nothing to learn",
                a.id, a.task
            )),
            (Answer::Several(c), _) => Decision::Refuse(format!(
                "annotation {} of task {} chooses {} classes ({}); Curio learns one class per object",
                a.id,
                a.task,
                c.len(),
                c.join(", ")
            )),
            (Answer::Label(l), Some(old)) if l == old => Decision::Unchanged,
            (Answer::Label(l), Some(old)) => Decision::Refuse(format!(
                "annotation {} of task {} was learned as `{old}`; the update to `{l}` is not learned: CBCL-PR cannot unlearn a class (delete the state file and annotate again to start over)",
                a.id, a.task
            )),
            (Answer::Skipped, Some(old)) => Decision::Refuse(format!(
                "annotation {} of task {} was learned as `{old}`; the update that skips it changes nothing: CBCL-PR cannot unlearn",
                a.id, a.task
            )),
            (Answer::Skipped, None) if before.is_some() => Decision::Unchanged,
            (Answer::Skipped, None) => Decision::Skip,
            (Answer::Label(l), None) => match self.learned_task(a.task) {
                Some((other, old)) if old == l => Decision::Refuse(format!(
                    "task {} was learned already, as `{old}`, from annotation {other}: annotation {} is not learned again",
                    a.task, a.id
                )),
                Some((other, old)) => Decision::Refuse(format!(
                    "task {} was learned as `{old}` from annotation {other}; annotation {} says `{l}`, which is not learned: CBCL-PR cannot unlearn",
                    a.task, a.id
                )),
                None => Decision::Learn(l.clone()),
            },
        }
    }

    /// Keep what [`Ledger::decide`] took from `a`: its label when `learned`, else a skip.
    pub fn record(&mut self, a: &Annotation, learned: Option<&str>) {
        self.annotations.insert(
            a.id,
            Entry {
                task: a.task,
                label: learned.map(str::to_string),
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ann(id: u64, task: u64, answer: Answer) -> Annotation {
        Annotation { id, task, answer }
    }
    fn label(l: &str) -> Answer {
        Answer::Label(l.into())
    }

    #[test]
    fn each_annotation_is_learned_once_and_never_unlearned() {
        let mut l = Ledger::default();
        let a = ann(1, 10, label("cup"));
        assert_eq!(l.decide(&a), Decision::Learn("cup".into()));
        l.record(&a, Some("cup"));
        assert_eq!(l.decide(&a), Decision::Unchanged, "a repeated delivery");
        assert!(
            matches!(l.decide(&ann(1, 10, label("pear"))), Decision::Refuse(m) if m.contains("cannot unlearn"))
        );
        assert!(matches!(
            l.decide(&ann(1, 10, Answer::Skipped)),
            Decision::Refuse(_)
        ));
        assert!(
            matches!(l.decide(&ann(2, 10, label("cup"))), Decision::Refuse(m) if m.contains("learned already"))
        );
        // A skip is kept, and an update of it that gives a label is learned.
        let s = ann(3, 11, Answer::Skipped);
        assert_eq!(l.decide(&s), Decision::Skip);
        l.record(&s, None);
        assert_eq!(l.decide(&s), Decision::Unchanged);
        assert_eq!(
            l.decide(&ann(3, 11, label("pear"))),
            Decision::Learn("pear".into())
        );
        assert!(matches!(
            l.decide(&ann(4, 12, Answer::NoChoice)),
            Decision::Refuse(_)
        ));
        let back: Ledger = serde_json::from_value(serde_json::to_value(&l).unwrap()).unwrap();
        assert_eq!(back, l);
    }
}
