//! What the person is told: the question, the learner's guess, why a pick was random, and
//! what the learner holds.

/// A question: which instance, shown how, and what the learner thinks it is.
#[derive(Debug, Clone, PartialEq)]
pub struct Question {
    /// Its id: the round it belongs to (1-based). An answer must carry it.
    pub id: u64,
    /// The instance (an opaque index into the prepared data).
    pub instance: usize,
    /// Its images' sources.
    pub images: Vec<String>,
    /// The learner's own guess and its probability, once something is learned.
    pub guess: Option<(String, f64)>,
    /// Chosen at random: the strategy had no information yet.
    pub fallback: bool,
    /// Classes known when it was asked.
    pub known: usize,
}

/// `n` and the noun, singular or plural: "1 class", "2 classes".
pub fn count(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

impl Question {
    /// Why it was chosen at random, when it was.
    pub fn random_reason(&self) -> Option<String> {
        self.fallback.then(|| match self.known {
            0 => "chosen at random: nothing learned yet".to_string(),
            k => format!(
                "chosen at random: with {} known, the strategy has nothing to go on yet",
                count(k, "class", "classes")
            ),
        })
    }

    /// The learner's guess as the person is told it; `None` before anything is learned. With
    /// one class known, its probability says nothing, so it is not given.
    pub fn guess_text(&self) -> Option<String> {
        let (name, p) = self.guess.as_ref()?;
        Some(match self.known {
            1 => format!("`{name}`, the only class I know so far"),
            _ => format!("`{name}` ({:.0}%)", 100.0 * p),
        })
    }
}

impl Progress {
    /// "2 classes, 5 clusters, 3 increments learned; test accuracy 61.0%".
    pub fn summary(&self) -> String {
        format!(
            "{}, {}, {} learned{}",
            count(self.classes, "class", "classes"),
            count(self.clusters, "cluster", "clusters"),
            count(self.increments, "increment", "increments"),
            self.accuracy.map_or(String::new(), |a| format!(
                "; test accuracy {:.1}%",
                100.0 * a
            ))
        )
    }
}

/// What the learner holds, for display.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Classes learned.
    pub classes: usize,
    /// Clusters in memory.
    pub clusters: usize,
    /// Increments learned.
    pub increments: usize,
    /// Test accuracy, when the data set has a test split and something is learned.
    pub accuracy: Option<f64>,
}
