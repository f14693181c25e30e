//! Stage 2's settings (`[stage2]` of a training config) and the λ of its six loss terms.

use super::{POINTS, TERMS, V};
use serde::{Deserialize, Serialize};

/// λ of the six terms (paper eq. 9, which gives no values). The defaults put each
/// weighted term within 10× of the data term at step 0 on the sample (METHOD.md §6): the
/// unweighted terms at step 0, over 16 batches of the tiny model and 6 of the paper's, are
/// data 0.16 / 0.17, joints 0.019 / 0.019 (m²), velocity 0.0050 / 0.0050 (m²), attraction
/// 0.14 / 0.10 (m), consistency 0.12 / 0.082 (m), penetration 0.0033 / 0.0041 (m), so
/// joints 10, velocity 20, penetration 20 and the rest 1 (`tests/it/normalise.rs` checks the
/// ratios on the sample).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage2Weights {
    pub data: f64,
    pub joints: f64,
    pub velocity: f64,
    pub attraction: f64,
    pub consistency: f64,
    pub penetration: f64,
}

impl Default for Stage2Weights {
    fn default() -> Self {
        Stage2Weights { data: 1.0, joints: 10.0, velocity: 20.0, attraction: 1.0, consistency: 1.0, penetration: 20.0 }
    }
}

impl Stage2Weights {
    pub fn as_array(&self) -> [f64; 6] {
        [self.data, self.joints, self.velocity, self.attraction, self.consistency, self.penetration]
    }
}

/// Stage 2's settings (`[stage2]` of a training config). The defaults are ManiDext's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage2Config {
    /// C in the condition.
    pub contact: bool,
    /// E_map in the condition.
    pub embedding: bool,
    /// The residual r_t in the condition.
    pub residual: bool,
    /// Probability that a sample's contact information is zeroed.
    pub mask_sample: f64,
    /// Otherwise, probability that a frame's is.
    pub mask_frame: f64,
    /// First step of the penetration loss: a fraction of the run's steps when ≤ 1 (paper:
    /// 250k of 300k), else a step. Resolved to a step when a run starts
    /// (`run.json`'s `pen_start_step`).
    pub pen_start: f64,
    /// Points on each object's surface the penetration term tests (area-weighted, seeded
    /// by the object's id, parts posed per frame; METHOD.md §6: 2 048).
    pub surface_points: usize,
    pub loss: Stage2Weights,
    /// The resolved first step, set by the training loop from `run.json` (never read from
    /// or written to a config file, not part of the config's hash).
    #[serde(skip)]
    pub pen_start_at: Option<u64>,
}

impl Default for Stage2Config {
    fn default() -> Self {
        Stage2Config {
            contact: true,
            embedding: true,
            residual: true,
            mask_sample: 0.2,
            mask_frame: 0.3,
            pen_start: 250.0 / 300.0,
            surface_points: 2048,
            loss: Stage2Weights::default(),
            pen_start_at: None,
        }
    }
}

impl Stage2Config {
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [("mask_sample", self.mask_sample), ("mask_frame", self.mask_frame)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("stage2.{name} = {p} must lie in [0, 1]"));
            }
        }
        if !(self.pen_start.is_finite() && self.pen_start >= 0.0) {
            return Err(format!("stage2.pen_start = {} must be a fraction or a step", self.pen_start));
        }
        if let Some((i, w)) = self.loss.as_array().iter().enumerate().find(|(_, w)| !(w.is_finite() && **w >= 0.0)) {
            return Err(format!("stage2.loss.{} = {w} must be a non-negative number", TERMS[i]));
        }
        if self.surface_points == 0 {
            return Err("stage2.surface_points must be at least 1: the penetration term tests them".into());
        }
        if self.residual && !self.embedding {
            return Err("stage2.residual needs stage2.embedding: the residual's weights come from the maps".into());
        }
        Ok(())
    }

    /// Values per frame of the condition for an embedding of width `dim`.
    pub fn condition_width(&self, dim: usize) -> usize {
        crate::learn::stage1::CONDITION
            + if self.contact { POINTS } else { 0 }
            + if self.embedding { POINTS * dim } else { 0 }
            + if self.residual { 2 * V * 3 } else { 0 }
    }

    /// The step from which the penetration term counts, for a run of `steps`: the resolved
    /// step when the loop has set it, else `pen_start` of `steps`.
    pub fn pen_start_step(&self, steps: u64) -> u64 {
        if let Some(step) = self.pen_start_at {
            return step;
        }
        if self.pen_start <= 1.0 { (self.pen_start * steps as f64).round() as u64 } else { self.pen_start as u64 }
    }
}
