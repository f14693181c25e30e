//! Stage 1's contact maps scored as a generative model's (issue 37): a sample commits to one
//! grasp, so one sample's AUC against the ground truth is not comparable with a mean
//! predictor's. Per sequence with K samples this scores each sample, the mean of the K
//! samples' C, the best of the K, the overlap (IoU) of the sampled contact set C > 0.5 with
//! the ground truth's, and which grasp ("mode") each sample's footprint is, over all object
//! points and over the object's **candidate points** (C > 0.5 in some training frame of
//! that object and hand), where the never-touched points cannot flatter a predictor.
//!
//! The priors: the train split's mean C per (hand, point) over the dataset (the prior of
//! before) and per object (the stronger one, for objects seen in training). A prior's
//! contact set, for the IoU, is its top n points of a frame's hand, n the number the ground
//! truth has in contact there (ties: the lower point index).
//!
//! Modes: per object, the train sequences' footprints (per hand and point: C > 0.5 in some
//! frame) clustered greedily in the data's order, a footprint joining the first mode whose
//! first footprint it overlaps by IoU ≥ [`MODE_IOU`]; a footprint (a sample's, a test
//! sequence's) is the mode it overlaps most, or none below [`MODE_MATCH`].
//!
//! Everything here is sums (histograms, counts), so that it pools over sequences like
//! [`super::Score`]; [`super::summary`] turns pooled rows into the reported figures.

use super::histogram::Histogram;
use schemas::BPS_POINTS;
use std::collections::BTreeMap;

/// (hand, point) slots of one frame: 2 × 512.
pub const SLOTS: usize = 2 * BPS_POINTS;
/// A train footprint joins a mode whose first footprint it overlaps at least this much.
pub const MODE_IOU: f64 = 0.3;
/// A footprint below this overlap with every mode is no mode.
pub const MODE_MATCH: f64 = 0.15;

/// Pooled |A ∩ B| and |A ∪ B|.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Overlap {
    pub intersection: u64,
    pub union: u64,
}

impl Overlap {
    pub fn add(&mut self, o: &Overlap) {
        self.intersection += o.intersection;
        self.union += o.union;
    }
    /// None when both sets are empty everywhere.
    pub fn iou(&self) -> Option<f64> {
        (self.union > 0).then(|| self.intersection as f64 / self.union as f64)
    }
}

/// The map scores of one row (a sample, or the ground truth with the sequence's
/// aggregates over its samples and the priors). Sums: see the module's comment.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapScore {
    /// This row's C on the candidate points (the all-point histogram is `Score::stage1`).
    pub candidates: Histogram,
    /// This row's contact set C > 0.5 against the ground truth's: [all points, candidates].
    pub overlap: [Overlap; 2],
    /// Ground-truth rows: the mean of the sequence's samples' C, [all, candidates].
    pub mean_of_samples: [Histogram; 2],
    /// Ground-truth rows: the sequence's best sample by its own AUC, [all, candidates].
    pub best_of_samples: [Histogram; 2],
    /// Ground-truth rows: the samples behind `mean_of_samples`.
    pub samples: u64,
    /// Ground-truth rows: the dataset prior on the candidates (all points: `Score::prior`).
    pub prior_candidates: Histogram,
    /// Ground-truth rows: the per-object prior, [all, candidates], and its top-n set's overlap.
    pub object_prior: [Histogram; 2],
    pub object_prior_overlap: [Overlap; 2],
    /// This row's footprint: a count per mode of its object (index), or in `no_mode`.
    pub modes: Vec<u64>,
    pub no_mode: u64,
    /// Generated rows: samples whose mode is the ground truth's, of those compared.
    pub mode_hits: u64,
    pub mode_checked: u64,
}

impl MapScore {
    pub fn add(&mut self, o: &MapScore) {
        self.candidates.add(&o.candidates);
        self.prior_candidates.add(&o.prior_candidates);
        for k in 0..2 {
            self.overlap[k].add(&o.overlap[k]);
            self.mean_of_samples[k].add(&o.mean_of_samples[k]);
            self.best_of_samples[k].add(&o.best_of_samples[k]);
            self.object_prior[k].add(&o.object_prior[k]);
            self.object_prior_overlap[k].add(&o.object_prior_overlap[k]);
        }
        self.samples += o.samples;
        if self.modes.len() < o.modes.len() {
            self.modes.resize(o.modes.len(), 0);
        }
        for (a, b) in self.modes.iter_mut().zip(&o.modes) {
            *a += b;
        }
        self.no_mode += o.no_mode;
        self.mode_hits += o.mode_hits;
        self.mode_checked += o.mode_checked;
    }
}

/// What the train split says about one object: its mean C per slot, its candidate slots and
/// its modes (each mode's first footprint, and the train footprints in it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObjectPrior {
    pub mean: Vec<f32>,
    pub candidates: Vec<bool>,
    pub modes: Vec<(Vec<bool>, u64)>,
}

/// One object's sums while the train split is read: Σ C and the count per slot, the
/// candidates so far, the modes so far.
type PriorSums = (Vec<f64>, Vec<f64>, Vec<bool>, Vec<(Vec<bool>, u64)>);

/// Accumulates [`ObjectPrior`]s from train sequences.
#[derive(Default)]
pub struct PriorBuilder {
    objects: BTreeMap<(String, String), PriorSums>,
}

impl PriorBuilder {
    /// One train sequence: C (frames × [`SLOTS`]) and hand presence (frames × 2).
    pub fn push(&mut self, dataset: &str, object: &str, contact: &[f32], present: &[bool]) {
        let (sum, count, candidates, modes) = self
            .objects
            .entry((dataset.to_owned(), object.to_owned()))
            .or_insert_with(|| (vec![0.0; SLOTS], vec![0.0; SLOTS], vec![false; SLOTS], Vec::new()));
        for (k, &c) in contact.iter().enumerate() {
            if present[2 * (k / SLOTS) + (k % SLOTS) / BPS_POINTS] {
                sum[k % SLOTS] += f64::from(c);
                count[k % SLOTS] += 1.0;
                candidates[k % SLOTS] |= c > 0.5;
            }
        }
        let print = footprint(contact, present);
        if print.iter().any(|&b| b) {
            match modes.iter_mut().find(|(first, _)| set_iou(first, &print) >= MODE_IOU) {
                Some(mode) => mode.1 += 1,
                None => modes.push((print, 1)),
            }
        }
    }

    pub fn finish(self) -> BTreeMap<(String, String), ObjectPrior> {
        self.objects
            .into_iter()
            .map(|(key, (sum, count, candidates, modes))| {
                let mean = sum.iter().zip(&count).map(|(s, c)| (s / c.max(1.0)) as f32).collect();
                (key, ObjectPrior { mean, candidates, modes })
            })
            .collect()
    }
}

/// Per slot: C > 0.5 in some frame where that hand is present.
pub fn footprint(contact: &[f32], present: &[bool]) -> Vec<bool> {
    let mut out = vec![false; SLOTS];
    for (k, &c) in contact.iter().enumerate() {
        if c > 0.5 && present[2 * (k / SLOTS) + (k % SLOTS) / BPS_POINTS] {
            out[k % SLOTS] = true;
        }
    }
    out
}

/// |A ∩ B| / |A ∪ B| of two slot sets (0 when both are empty).
pub fn set_iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut i, mut u) = (0u64, 0u64);
    for (&x, &y) in a.iter().zip(b) {
        i += u64::from(x && y);
        u += u64::from(x || y);
    }
    if u == 0 { 0.0 } else { i as f64 / u as f64 }
}

/// The mode a footprint overlaps most (the first on ties), None below [`MODE_MATCH`] or
/// when the footprint is empty.
pub fn mode_of(modes: &[(Vec<bool>, u64)], print: &[bool]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (m, (first, _)) in modes.iter().enumerate() {
        let iou = set_iou(first, print);
        if best.is_none_or(|(_, b)| iou > b) {
            best = Some((m, iou));
        }
    }
    best.filter(|&(_, iou)| iou >= MODE_MATCH).map(|(m, _)| m)
}

/// One map's scores against the labels (frames × [`SLOTS`], None where the hand is absent).
pub struct Truth<'a> {
    pub labels: &'a [Option<bool>],
    /// The object's prior, when the object is seen in training.
    pub prior: Option<&'a ObjectPrior>,
}

impl Truth<'_> {
    fn candidate(&self, slot: usize) -> bool {
        self.prior.is_some_and(|p| p.candidates[slot])
    }

    /// The histogram of `scores` over the candidate slots.
    pub fn candidate_histogram(&self, scores: &[f32]) -> Histogram {
        let mut h = Histogram::default();
        for (k, (&s, l)) in scores.iter().zip(self.labels).enumerate() {
            if let Some(l) = l
                && self.candidate(k % SLOTS)
            {
                h.push(s, *l);
            }
        }
        h
    }

    /// The histogram of `scores` over every present slot.
    pub fn histogram(&self, scores: &[f32]) -> Histogram {
        let mut h = Histogram::default();
        for (&s, l) in scores.iter().zip(self.labels) {
            if let Some(l) = l {
                h.push(s, *l);
            }
        }
        h
    }

    /// The overlap of the set C > 0.5 with the truth's, [all, candidates].
    pub fn overlap(&self, scores: &[f32]) -> [Overlap; 2] {
        let mut out = [Overlap::default(); 2];
        for (k, (&s, l)) in scores.iter().zip(self.labels).enumerate() {
            if let Some(l) = *l {
                let (a, b) = (s > 0.5, l);
                for (scope, o) in out.iter_mut().enumerate() {
                    if scope == 0 || self.candidate(k % SLOTS) {
                        o.intersection += u64::from(a && b);
                        o.union += u64::from(a || b);
                    }
                }
            }
        }
        out
    }

    /// The overlap of a fixed per-slot score's top n of each frame's hand (n: the truth's
    /// count there, in the scope) with the truth's set, [all, candidates].
    pub fn top_n_overlap(&self, per_slot: &[f32]) -> [Overlap; 2] {
        let mut out = [Overlap::default(); 2];
        let frames = self.labels.len() / SLOTS;
        for (scope, overlap) in out.iter_mut().enumerate() {
            // the order of the slots of each hand by score, highest first, then index
            for hand in 0..2 {
                let slots: Vec<usize> =
                    (hand * BPS_POINTS..(hand + 1) * BPS_POINTS).filter(|&j| scope == 0 || self.candidate(j)).collect();
                let mut order = slots.clone();
                order.sort_by(|&a, &b| per_slot[b].total_cmp(&per_slot[a]).then(a.cmp(&b)));
                for f in 0..frames {
                    let row = &self.labels[f * SLOTS..(f + 1) * SLOTS];
                    if row[hand * BPS_POINTS].is_none() {
                        continue; // the hand is absent
                    }
                    let truth = slots.iter().filter(|&&j| row[j] == Some(true)).count();
                    let chosen = &order[..truth];
                    let inter = chosen.iter().filter(|&&j| row[j] == Some(true)).count();
                    overlap.intersection += inter as u64;
                    overlap.union += (2 * truth - inter) as u64;
                }
            }
        }
        out
    }

    /// A sample's (or the truth's own) map scores, its mode and whether it is `truth_mode`.
    pub fn score(&self, scores: &[f32], present: &[bool], truth_mode: Option<usize>) -> MapScore {
        let mut out = MapScore {
            candidates: self.candidate_histogram(scores),
            overlap: self.overlap(scores),
            ..Default::default()
        };
        if let Some(prior) = self.prior {
            out.modes = vec![0; prior.modes.len()];
            match mode_of(&prior.modes, &footprint(scores, present)) {
                Some(m) => out.modes[m] += 1,
                None => out.no_mode += 1,
            }
            if let Some(t) = truth_mode {
                out.mode_checked = 1;
                out.mode_hits = u64::from(out.modes.get(t).is_some_and(|&c| c > 0));
            }
        }
        out
    }

    /// The aggregates over a sequence's samples (their C, same length as the labels), the
    /// object prior's scores, into a ground-truth row's map score.
    pub fn aggregate(&self, into: &mut MapScore, samples: &[&[f32]]) {
        if let Some(prior) = self.prior {
            let tiled: Vec<f32> = (0..self.labels.len()).map(|k| prior.mean[k % SLOTS]).collect();
            into.object_prior = [self.histogram(&tiled), self.candidate_histogram(&tiled)];
            into.object_prior_overlap = self.top_n_overlap(&prior.mean);
        }
        if samples.is_empty() {
            return;
        }
        let n = samples.len() as f32;
        let mean: Vec<f32> = (0..self.labels.len()).map(|k| samples.iter().map(|s| s[k]).sum::<f32>() / n).collect();
        into.mean_of_samples = [self.histogram(&mean), self.candidate_histogram(&mean)];
        for scope in 0..2 {
            let hists: Vec<Histogram> = samples
                .iter()
                .map(|s| if scope == 0 { self.histogram(s) } else { self.candidate_histogram(s) })
                .collect();
            let mut best: Option<(usize, f64)> = None;
            for (k, h) in hists.iter().enumerate() {
                if let Some(auc) = h.auc()
                    && best.is_none_or(|(_, b)| auc > b)
                {
                    best = Some((k, auc));
                }
            }
            // no sample with an AUC (one label class in the scope): the first, so that the
            // best of K pools the same points as the mean of K
            into.best_of_samples[scope] = hists[best.map_or(0, |(k, _)| k)].clone();
        }
        into.samples = samples.len() as u64;
    }
}
