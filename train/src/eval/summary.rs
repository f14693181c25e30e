//! Stage 1's reported figures from evaluated rows: the per-dataset summary of the maps'
//! scores ([`super::maps`]), the mode coverage per object, and both as text.

use super::maps::{MapScore, ObjectPrior};
use super::score::SequenceScore;
use std::collections::BTreeMap;

/// Stage 1's reported figures on one dataset: per row label, [AUC all, AUC candidates, IoU
/// all, IoU candidates] (None where not defined), the K and the mode accuracy.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage1Summary {
    pub dataset: String,
    pub sequences: usize,
    pub samples: usize,
    pub rows: Vec<(String, [Option<f64>; 4])>,
    /// The share of samples whose mode is their sequence's ground truth's.
    pub mode_accuracy: Option<f64>,
}

/// The stage-1 summary per dataset from evaluated rows (those of data sequences).
pub fn stage1_summary(rows: &[SequenceScore]) -> Vec<Stage1Summary> {
    let mut datasets: BTreeMap<&str, Vec<&SequenceScore>> = BTreeMap::new();
    for r in rows {
        datasets.entry(&r.dataset).or_default().push(r);
    }
    let mut out = Vec::new();
    for (dataset, rows) in datasets {
        let truth: Vec<&SequenceScore> = rows.iter().copied().filter(|r| r.method == "ground truth").collect();
        if truth.is_empty() {
            continue;
        }
        let mut t = super::Score::default();
        for r in &truth {
            t.add(&r.score);
        }
        let m = &t.maps;
        // per sample index: the pooled histograms and overlaps of that sample over sequences
        let mut per_sample: BTreeMap<u32, super::Score> = BTreeMap::new();
        for r in rows.iter().filter(|r| r.method == "generated") {
            if let Some(k) = r.sample
                && truth.iter().any(|t| t.sequence_id == r.sequence_id)
            {
                per_sample.entry(k).or_default().add(&r.score);
            }
        }
        let mean = |f: &dyn Fn(&super::Score) -> Option<f64>| -> Option<f64> {
            let v: Vec<f64> = per_sample.values().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let (mut hits, mut checked) = (0u64, 0u64);
        for s in per_sample.values() {
            hits += s.maps.mode_hits;
            checked += s.maps.mode_checked;
        }
        let table = vec![
            ("ground truth".to_owned(), [t.stage1.auc(), m.candidates.auc(), m.overlap[0].iou(), m.overlap[1].iou()]),
            ("prior (dataset)".to_owned(), [t.prior.auc(), m.prior_candidates.auc(), None, None]),
            (
                "prior (object)".to_owned(),
                [
                    m.object_prior[0].auc(),
                    m.object_prior[1].auc(),
                    m.object_prior_overlap[0].iou(),
                    m.object_prior_overlap[1].iou(),
                ],
            ),
            (
                "stage 1, per sample".to_owned(),
                [
                    mean(&|s| s.stage1.auc()),
                    mean(&|s| s.maps.candidates.auc()),
                    mean(&|s| s.maps.overlap[0].iou()),
                    mean(&|s| s.maps.overlap[1].iou()),
                ],
            ),
            (
                format!("stage 1, mean of {}", per_sample.len()),
                [m.mean_of_samples[0].auc(), m.mean_of_samples[1].auc(), None, None],
            ),
            (
                format!("stage 1, best of {}", per_sample.len()),
                [m.best_of_samples[0].auc(), m.best_of_samples[1].auc(), None, None],
            ),
        ];
        out.push(Stage1Summary {
            dataset: dataset.to_owned(),
            sequences: truth.len(),
            samples: per_sample.len(),
            rows: table,
            mode_accuracy: (checked > 0).then(|| hits as f64 / checked as f64),
        });
    }
    out
}

/// Mode coverage per (dataset, object): per mode, the train sequences in it, the test
/// sequences' ground truth in it and the samples in it (the last slot: no mode), and the
/// coverage Σ_m min(sampled share, test share) (1: the samples' grasps occur as often as
/// the test data's).
#[derive(Clone, Debug, PartialEq)]
pub struct ModeSummary {
    pub dataset: String,
    pub object: String,
    pub train: Vec<u64>,
    pub test: Vec<u64>,
    pub sampled: Vec<u64>,
    pub coverage: Option<f64>,
}

/// [`ModeSummary`] rows from evaluated rows and the priors they were scored with.
pub fn mode_summary(rows: &[SequenceScore], priors: &BTreeMap<(String, String), ObjectPrior>) -> Vec<ModeSummary> {
    let mut pooled: BTreeMap<(String, String), (MapScore, MapScore)> = BTreeMap::new();
    for r in rows {
        let slot = pooled.entry((r.dataset.clone(), r.object.clone())).or_default();
        match r.method.as_str() {
            "ground truth" => slot.0.add(&r.score.maps),
            _ => slot.1.add(&r.score.maps),
        }
    }
    let mut out = Vec::new();
    for ((dataset, object), (truth, sampled)) in pooled {
        let Some(prior) = priors.get(&(dataset.clone(), object.clone())) else { continue };
        let n = prior.modes.len();
        let counts = |m: &MapScore| -> Vec<u64> {
            let mut v: Vec<u64> = (0..n).map(|k| m.modes.get(k).copied().unwrap_or(0)).collect();
            v.push(m.no_mode);
            v
        };
        let (test, sampled) = (counts(&truth), counts(&sampled));
        let (tn, sn): (u64, u64) = (test.iter().sum(), sampled.iter().sum());
        let coverage = (tn > 0 && sn > 0)
            .then(|| (0..n).map(|k| (test[k] as f64 / tn as f64).min(sampled[k] as f64 / sn as f64)).sum::<f64>());
        let mut train: Vec<u64> = prior.modes.iter().map(|(_, c)| *c).collect();
        train.push(0);
        out.push(ModeSummary { dataset, object, train, test, sampled, coverage });
    }
    out
}

/// The stage-1 and mode tables as text.
pub fn stage1_table(summary: &[Stage1Summary], modes: &[ModeSummary]) -> String {
    let cell = |v: Option<f64>| v.map_or("-".to_owned(), |x| format!("{x:.3}"));
    let mut out = String::new();
    for s in summary {
        out.push_str(&format!(
            "\nstage 1's contact maps, {}: {} sequences × {} samples (candidates: the points in contact in some training frame of the object)\n",
            s.dataset, s.sequences, s.samples
        ));
        out.push_str(&format!(
            "{:<22} {:>9} {:>10} {:>9} {:>10}\n",
            "predictor", "AUC all", "AUC cand", "IoU all", "IoU cand"
        ));
        for (label, v) in &s.rows {
            out.push_str(&format!(
                "{label:<22} {:>9} {:>10} {:>9} {:>10}\n",
                cell(v[0]),
                cell(v[1]),
                cell(v[2]),
                cell(v[3])
            ));
        }
        out.push_str(&format!("mode accuracy (a sample's grasp is its sequence's): {}\n", cell(s.mode_accuracy)));
    }
    if !modes.is_empty() {
        out.push_str("\nmodes per object (train footprints clustered; counts per mode, the last: none)\n");
        out.push_str(&format!(
            "{:<10} {:<16} {:<22} {:<22} {:<22} {:>9}\n",
            "dataset", "object", "train", "test truth", "sampled", "coverage"
        ));
        let list = |v: &[u64]| v.iter().map(u64::to_string).collect::<Vec<_>>().join(" ");
        for m in modes {
            out.push_str(&format!(
                "{:<10} {:<16} {:<22} {:<22} {:<22} {:>9}\n",
                m.dataset,
                m.object,
                list(&m.train),
                list(&m.test),
                list(&m.sampled),
                cell(m.coverage)
            ));
        }
    }
    out
}
