//! The references a gate is calibrated on without pool labels: the learner's own units scored
//! with themselves, or their whole class, left out.

use crate::{Aggregate, Exclude, NoveltyModel, Reference};

/// Novelty scores of the learner's own clusters, for calibrating a gate without pool labels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct References {
    /// Clusters scored with only themselves left out: what a new mode of a known class scores.
    pub known: Vec<f64>,
    /// Clusters scored with their whole class left out: what an unseen class scores.
    pub unseen: Vec<f64>,
}

impl NoveltyModel {
    /// The reference units of class `j`: groups of cluster positions. With
    /// [`Reference::Instances`], the clusters sharing an origin form one group (in order of
    /// origin) and untagged clusters are groups of one; with [`Reference::Clusters`], every
    /// cluster is a group.
    fn units(&self, j: usize, by: Reference) -> Vec<Vec<usize>> {
        let n = self.n_clusters(j);
        let start = self.classes[j].clusters.start;
        let mut groups: Vec<(Option<u64>, Vec<usize>)> = Vec::new();
        for c in 0..n {
            match (by, self.origins[start + c]) {
                (Reference::Instances, Some(o)) => match groups.iter_mut().find(|g| g.0 == Some(o))
                {
                    Some(g) => g.1.push(c),
                    None => groups.push((Some(o), vec![c])),
                },
                _ => groups.push((None, vec![c])),
            }
        }
        groups.into_iter().map(|g| g.1).collect()
    }

    /// Scores of the learner's own memory that calibrate a gate without pool labels. `known`:
    /// each unit (see [`Reference`]) of a class with at least two units, scored with that unit
    /// left out. `unseen`: each unit scored with its whole class left out (needs two classes).
    /// At most `max_per_class` units of each class are used (evenly spaced), to bound the cost.
    pub fn references(&self, by: Reference, max_per_class: usize) -> References {
        let mut known = Vec::new();
        let mut unseen = Vec::new();
        for j in 0..self.classes.len() {
            let units = self.units(j, by);
            let step = units.len().div_ceil(max_per_class.max(1)).max(1);
            for g in units.iter().step_by(step) {
                let unit = |ex: Exclude<'_>| match self.params.aggregate {
                    Aggregate::MeanVector => self.score(&self.group_point(j, g), ex),
                    Aggregate::Min => g
                        .iter()
                        .filter_map(|&c| self.score(&self.group_point(j, &[c]), ex))
                        .reduce(f64::min),
                };
                if units.len() >= 2 {
                    known.extend(unit(Exclude::Clusters(j, g)));
                }
                if self.classes.len() >= 2 {
                    unseen.extend(unit(Exclude::Class(j)));
                }
            }
        }
        References { known, unseen }
    }
}
