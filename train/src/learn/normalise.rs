//! Standardisation of the diffused variables and of the conditions (METHOD.md §6,
//! Normalisation): `x̃ = (x − μ) / σ` per feature, or per documented group of features, with
//! μ and σ from the train split, stored with the run (`norm_stats.json`, named with its
//! sha256 in `run.json`) and inverted where natural units are needed (the losses, the
//! residual's MANO pass, the sampler's output).
//!
//! A vector of a stage is cut into [`Segment`]s of consecutive values; value `i` of a
//! segment uses `mean[i % period]` and `std[(i % period) / stride]`: a segment is centred
//! per feature (`period = width`) or per group (e.g. `period = d` for E_map: one μ per
//! embedding coordinate over every point and hand), and each σ is pooled over `stride`
//! consecutive features around their own means (e.g. one σ per 3-vector of a hand: its
//! translation, each column of a joint's rotation; one for all of ω's six values), so that a
//! feature that barely moves on the train split (a cosine near 1) is not blown up by its
//! own tiny σ. A segment that is not `centred` keeps μ = 0 and takes σ as the root mean
//! square (the residual, whose 0 means "no weight"). A group that is constant on the
//! train split (σ < [`MIN_STD`]) is only centred (σ = 1).

use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// Below this a feature's σ counts as 0 and is taken as 1.
pub const MIN_STD: f64 = 1e-6;

/// How one segment of a vector is standardised.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentSpec {
    pub name: &'static str,
    pub width: usize,
    /// Values sharing one μ are `period` apart (`width`: per feature).
    pub period: usize,
    /// Consecutive μ slots sharing one σ (divides `period`).
    pub stride: usize,
    /// false: μ = 0 and σ is the root mean square.
    pub centred: bool,
}

impl SegmentSpec {
    /// One μ and σ per feature.
    pub const fn per_feature(name: &'static str, width: usize) -> SegmentSpec {
        SegmentSpec { name, width, period: width, stride: 1, centred: true }
    }
    /// One μ per feature, one σ per `stride` consecutive features.
    pub const fn pooled(name: &'static str, width: usize, stride: usize) -> SegmentSpec {
        SegmentSpec { name, width, period: width, stride, centred: true }
    }
    /// One μ and σ per position in a period of `period` values.
    pub const fn grouped(name: &'static str, width: usize, period: usize) -> SegmentSpec {
        SegmentSpec { name, width, period, stride: 1, centred: true }
    }
}

/// One segment's statistics as stored: `mean` has `period` values, `std` `period / stride`
/// (value `i` uses `mean[i % period]`, `std[(i % period) / stride]`), and `count` says how
/// many values each μ was taken over.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    pub name: String,
    pub width: usize,
    pub centred: bool,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub count: Vec<u64>,
}

/// A stage's statistics: of the diffused target and of the condition (`norm_stats.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Statistics {
    pub stage: String,
    /// The split they were taken over, its sequences and valid frames.
    pub split: String,
    pub sequences: usize,
    pub frames: u64,
    /// false: every μ is 0 and every σ 1 (the config's `normalise = false`).
    pub normalised: bool,
    pub target: Vec<Segment>,
    pub condition: Vec<Segment>,
}

/// Which vector of a stage a value belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    Target,
    Condition,
}

/// Sums of values, their squares and counts per (segment, position in its period), in
/// f64 and in the order the values come (deterministic).
#[derive(Clone, Debug)]
pub struct Accumulator {
    specs: [Vec<SegmentSpec>; 2],
    sums: [Vec<Vec<(f64, f64, u64)>>; 2],
    pub frames: u64,
}

impl Accumulator {
    pub fn new(target: Vec<SegmentSpec>, condition: Vec<SegmentSpec>) -> Accumulator {
        for s in target.iter().chain(&condition) {
            assert!(
                s.stride > 0 && s.period.is_multiple_of(s.stride) && s.width.is_multiple_of(s.period),
                "segment {}: period {} and stride {} for {} values",
                s.name,
                s.period,
                s.stride,
                s.width
            );
        }
        let zeros = |specs: &[SegmentSpec]| specs.iter().map(|s| vec![(0.0, 0.0, 0); s.period]).collect();
        Accumulator { sums: [zeros(&target), zeros(&condition)], specs: [target, condition], frames: 0 }
    }

    fn index(part: Part) -> usize {
        match part {
            Part::Target => 0,
            Part::Condition => 1,
        }
    }

    /// The segment of `part` called `name`.
    pub fn segment(&self, part: Part, name: &str) -> Option<usize> {
        self.specs[Self::index(part)].iter().position(|s| s.name == name)
    }

    /// Adds `values` at positions `offset..` of segment `segment` of `part`.
    pub fn add(&mut self, part: Part, segment: usize, offset: usize, values: &[f32]) {
        let p = Self::index(part);
        let period = self.specs[p][segment].period;
        debug_assert!(offset + values.len() <= self.specs[p][segment].width, "values past the segment");
        let sums = &mut self.sums[p][segment];
        for (i, &v) in values.iter().enumerate() {
            let slot = &mut sums[(offset + i) % period];
            let v = f64::from(v);
            slot.0 += v;
            slot.1 += v * v;
            slot.2 += 1;
        }
    }

    /// Adds one whole vector of `part` (every segment's values, in order).
    pub fn add_row(&mut self, part: Part, row: &[f32]) {
        let used = self.add_span(part, 0, row);
        debug_assert_eq!(used, self.specs[Self::index(part)].len(), "a row of another width");
    }

    /// Adds `values` to whole consecutive segments of `part` from segment `first`; returns
    /// the segment after the last one filled.
    pub fn add_span(&mut self, part: Part, first: usize, values: &[f32]) -> usize {
        let p = Self::index(part);
        let (mut at, mut k) = (0, first);
        while at < values.len() {
            let width = self.specs[p][k].width;
            self.add(part, k, 0, &values[at..at + width]);
            at += width;
            k += 1;
        }
        k
    }

    /// The statistics so far (a segment with no values yet has μ = 0, σ = 1).
    pub fn finish(&self, stage: &str, split: &str, sequences: usize, normalised: bool) -> Statistics {
        let segments = |p: usize| -> Vec<Segment> {
            self.specs[p]
                .iter()
                .zip(&self.sums[p])
                .map(|(spec, sums)| {
                    let mean_of = |&(sum, _, n): &(f64, f64, u64)| {
                        if n == 0 || !normalised || !spec.centred { 0.0 } else { sum / n as f64 }
                    };
                    let mean: Vec<f32> = sums.iter().map(|s| mean_of(s) as f32).collect();
                    // σ pooled over each group of `stride` slots, around each slot's own μ
                    let std: Vec<f32> = sums
                        .chunks(spec.stride)
                        .map(|group| {
                            let n: u64 = group.iter().map(|s| s.2).sum();
                            if n == 0 || !normalised {
                                return 1.0;
                            }
                            let squares: f64 = group.iter().map(|s| s.1 - s.2 as f64 * mean_of(s).powi(2)).sum();
                            let s = (squares / n as f64).max(0.0).sqrt();
                            if s < MIN_STD { 1.0 } else { s as f32 }
                        })
                        .collect();
                    Segment {
                        name: spec.name.to_owned(),
                        width: spec.width,
                        centred: spec.centred,
                        mean,
                        std,
                        count: sums.iter().map(|s| s.2).collect(),
                    }
                })
                .collect()
        };
        Statistics {
            stage: stage.to_owned(),
            split: split.to_owned(),
            sequences,
            frames: self.frames,
            normalised,
            target: segments(0),
            condition: segments(1),
        }
    }
}

impl Statistics {
    /// The first difference from `other` beyond a relative `tolerance` of each σ (names,
    /// widths and counts exactly), as a sentence; None when they agree.
    pub fn difference(&self, other: &Statistics, tolerance: f64) -> Option<String> {
        let head = |s: &Statistics| (s.stage.clone(), s.split.clone(), s.sequences, s.frames, s.normalised);
        if head(self) != head(other) {
            return Some(format!(
                "taken over {} sequences, {} frames of split {:?} (normalised: {}), not {} sequences, {} frames of {:?} \
                 (normalised: {})",
                self.sequences,
                self.frames,
                self.split,
                self.normalised,
                other.sequences,
                other.frames,
                other.split,
                other.normalised
            ));
        }
        for (what, a, b) in [("target", &self.target, &other.target), ("condition", &self.condition, &other.condition)]
        {
            if a.len() != b.len() {
                return Some(format!("the {what} has {} segments, not {}", a.len(), b.len()));
            }
            for (x, y) in a.iter().zip(b) {
                if (&x.name, x.width, x.centred, &x.count) != (&y.name, y.width, y.centred, &y.count) {
                    return Some(format!("the {what} segment {} differs in its shape or counts", x.name));
                }
                if (x.mean.len(), x.std.len()) != (y.mean.len(), y.std.len()) {
                    return Some(format!("the {what} segment {} is grouped otherwise", x.name));
                }
                let stride = x.mean.len() / x.std.len().max(1);
                for k in 0..x.mean.len() {
                    let g = k / stride;
                    let scale = f64::from(x.std[g].max(y.std[g]));
                    let (dm, ds) = (f64::from(x.mean[k] - y.mean[k]).abs(), f64::from(x.std[g] - y.std[g]).abs());
                    if dm > tolerance * scale || ds > tolerance * scale {
                        return Some(format!(
                            "the {what} segment {} value {k}: mean {} std {} against mean {} std {}",
                            x.name, x.mean[k], x.std[g], y.mean[k], y.std[g]
                        ));
                    }
                }
            }
        }
        None
    }
}

/// μ and σ of a whole vector on a device, `[1, 1, W]`: `normalise` and `denormalise` a
/// `[B, L, W]` tensor. The identity (μ = 0, σ = 1) changes no value (`denormalise` turns
/// −0 into +0).
#[derive(Clone, Debug)]
pub struct Normaliser {
    mean: Tensor<3>,
    std: Tensor<3>,
    width: usize,
}

impl Normaliser {
    pub fn identity(width: usize, device: &Device) -> Normaliser {
        Normaliser { mean: Tensor::zeros([1, 1, width], device), std: Tensor::ones([1, 1, width], device), width }
    }

    /// The vector of `segments`, refused when their widths do not add up to `width`.
    pub fn new(segments: &[Segment], width: usize, device: &Device) -> Result<Normaliser, String> {
        let total: usize = segments.iter().map(|s| s.width).sum();
        if total != width {
            return Err(format!(
                "the statistics' segments ({}) hold {total} values per frame, the stage {width}",
                segments.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")
            ));
        }
        let (mut mean, mut std) = (Vec::with_capacity(width), Vec::with_capacity(width));
        for s in segments {
            let p = s.mean.len();
            if p == 0 || s.std.is_empty() || !p.is_multiple_of(s.std.len()) || !s.width.is_multiple_of(p) {
                return Err(format!("segment {}: {} means and {} stds for {} values", s.name, p, s.std.len(), s.width));
            }
            let stride = p / s.std.len();
            if let Some(bad) = s.std.iter().chain(&s.mean).find(|v| !v.is_finite()) {
                return Err(format!("segment {}: a value {bad}", s.name));
            }
            if let Some(bad) = s.std.iter().find(|&&v| v <= 0.0) {
                return Err(format!("segment {}: σ = {bad} is not positive", s.name));
            }
            for i in 0..s.width {
                mean.push(s.mean[i % p]);
                std.push(s.std[(i % p) / stride]);
            }
        }
        let t = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [1, 1, width]), device);
        Ok(Normaliser { mean: t(mean), std: t(std), width })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    /// `(x − μ) / σ`.
    pub fn normalise(&self, x: Tensor<3>) -> Tensor<3> {
        (x - self.mean.clone()) / self.std.clone()
    }

    /// `x σ + μ`.
    pub fn denormalise(&self, x: Tensor<3>) -> Tensor<3> {
        x * self.std.clone() + self.mean.clone()
    }

    /// The values `start..start + width` of the vector.
    pub fn narrow(&self, start: usize, width: usize) -> Normaliser {
        Normaliser {
            mean: self.mean.clone().narrow(2, start, width),
            std: self.std.clone().narrow(2, start, width),
            width,
        }
    }

    /// μ and σ as vectors (for tests and reports).
    pub fn values(&self) -> (Vec<f32>, Vec<f32>) {
        let v = |t: &Tensor<3>| t.clone().into_data().try_to_vec::<f32>().expect("f32");
        (v(&self.mean), v(&self.std))
    }
}

/// The normalisers of a stage: of its target and of its condition.
#[derive(Clone, Debug)]
pub struct Normalisers {
    pub target: Normaliser,
    pub condition: Normaliser,
}

impl Normalisers {
    pub fn identity(target: usize, condition: usize, device: &Device) -> Normalisers {
        Normalisers { target: Normaliser::identity(target, device), condition: Normaliser::identity(condition, device) }
    }

    pub fn new(stats: &Statistics, target: usize, condition: usize, device: &Device) -> Result<Normalisers, String> {
        Ok(Normalisers {
            target: Normaliser::new(&stats.target, target, device).map_err(|e| format!("target: {e}"))?,
            condition: Normaliser::new(&stats.condition, condition, device).map_err(|e| format!("condition: {e}"))?,
        })
    }
}

/// A standard normal value from two uniform draws (Box–Muller), for noise that must not
/// depend on the device (the residual's statistics).
pub fn standard_normal(rng: &mut pipeline::geometry::rng::SplitMix64) -> f32 {
    let u1 = (rng.next_53() + 1.0) / ((1u64 << 53) as f64 + 1.0);
    let u2 = rng.next_53() / (1u64 << 53) as f64;
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooled_sigmas_are_taken_around_each_features_own_mean_and_expanded_by_stride() {
        // a segment of 6 features with one σ per 3, a non-centred one, a constant one
        let specs = vec![
            SegmentSpec::pooled("pooled", 6, 3),
            SegmentSpec { name: "rms", width: 2, period: 1, stride: 1, centred: false },
            SegmentSpec::per_feature("constant", 1),
        ];
        let mut acc = Accumulator::new(Vec::new(), specs);
        acc.add_row(Part::Condition, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 3.0, -4.0, 7.0]);
        acc.add_row(Part::Condition, &[3.0, 2.0, 1.0, 8.0, 5.0, 2.0, 3.0, -4.0, 7.0]);
        let stats = acc.finish("test", "train", 1, true);
        let [pooled, rms, constant] = [0, 1, 2].map(|k| &stats.condition[k]);
        // by hand: μ = (2, 2, 2, 6, 5, 4); deviations (∓1, 0, ±1) and (∓2, 0, ±2) over 6 values
        assert_eq!(pooled.mean, [2.0, 2.0, 2.0, 6.0, 5.0, 4.0]);
        let expect = [(4.0f64 / 6.0).sqrt() as f32, (16.0f64 / 6.0).sqrt() as f32];
        assert_eq!(pooled.std, expect);
        assert_eq!(pooled.count, [2; 6]);
        // not centred: μ = 0, σ the root mean square of 3, −4, 3, −4
        assert_eq!((rms.mean.as_slice(), rms.std.as_slice()), ([0.0f32].as_slice(), [12.5f32.sqrt()].as_slice()));
        // constant: centred only
        assert_eq!((constant.mean[0], constant.std[0]), (7.0, 1.0));
        let device = burn::tensor::Device::flex();
        let norm = Normaliser::new(&stats.condition, 9, &device).unwrap();
        let (mean, std) = norm.values();
        assert_eq!(mean, [2.0, 2.0, 2.0, 6.0, 5.0, 4.0, 0.0, 0.0, 7.0]);
        assert_eq!(
            std,
            [expect[0], expect[0], expect[0], expect[1], expect[1], expect[1], 12.5f32.sqrt(), 12.5f32.sqrt(), 1.0]
        );
        // and a vector of another width is refused
        assert!(Normaliser::new(&stats.condition, 10, &device).is_err());
        // a change beyond the tolerance of a σ is found, one within it is not
        let mut other = stats.clone();
        other.condition[0].mean[4] += 1e-6;
        assert_eq!(stats.difference(&other, 1e-4), None);
        other.condition[0].mean[4] += 0.01;
        assert!(stats.difference(&other, 1e-4).unwrap().contains("pooled value 4"));
    }
}
