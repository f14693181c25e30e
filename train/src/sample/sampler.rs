//! The two-stage sampler: stage 1's maps, the correspondences derived from them, stage 2's
//! hands with the residual recomputed at every step; long sequences in windows that share
//! frames, inpainted and crossfaded ([`window_plan`], [`stitch`]).

use super::{ABSENT, POINTS, SampleOptions, SequenceInput, V};
use crate::data::{Columns, PrepData, Values, Window};
use crate::learn::diffusion::{Schedule, Update};
use crate::learn::noise;
use crate::learn::stage1::Stage1;
use crate::learn::stage2::{self, Stage2, WindowContext};
use crate::run::{self, Result, RunError, TrainedRun};
use crate::sample::generated::{RunRef, Sample};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use schemas::BPS_POINTS;
use schemas::tables::frames;
use std::collections::BTreeMap;
use std::path::Path;

/// The windows of a sequence of `frames` frames: (first frame, frames shared with the
/// previous window). Consecutive windows share `overlap` frames; the last one ends at the
/// sequence's end (and may share more); a sequence of at most `length` frames is one window.
pub fn window_plan(frames: usize, length: usize, overlap: usize) -> Vec<(usize, usize)> {
    assert!(overlap < length, "the overlap must be shorter than the window");
    let mut plan = vec![(0, 0)];
    let mut end = length;
    while end < frames {
        let start = (end - overlap).min(frames - length);
        plan.push((start, end - start));
        end = start + length;
    }
    plan
}

/// Writes a window's first `valid` frames (`width` values each) into `out` from frame
/// `start`: over the first `known` frames (already in `out`) a linear crossfade, weight
/// `(f + 1)/(known + 1)` on the window at shared frame f; the window's values after them.
pub fn stitch(out: &mut [f32], width: usize, window: &[f32], start: usize, known: usize, valid: usize) {
    for f in 0..valid {
        let a = if f < known { (f + 1) as f32 / (known + 1) as f32 } else { 1.0 };
        let (to, from) = (&mut out[(start + f) * width..(start + f + 1) * width], &window[f * width..(f + 1) * width]);
        for (o, w) in to.iter_mut().zip(from) {
            *o = (1.0 - a) * *o + a * w;
        }
    }
}

/// The denoiser's prediction x̂0 from `(x_k, the base step of each sample, the condition)`:
/// a trained model's forward pass, or any function of them (tests use oracles).
pub type Predict<'a> = dyn Fn(Tensor<3>, &[usize], Tensor<3>) -> Tensor<3> + 'a;

/// The ancestral sampling loop over one batch of windows `[S, L, W]`: from
/// `x_K = noise(K, 0)`, for k = K−1 … 0, the first `known` frames replaced by
/// `q_sample(known_x0, k, noise(k, 1))` (inpainting), `c = condition(x_k)`,
/// `x̂0 = post(predict(x_k, timesteps[k], c))` and x_{k−1} from them by `update`
/// ([`Schedule::step`]; DDPM: `μ(x̂0, x_k) + 1[k≠0] σ_k noise(k, 2)`); every x zero on the
/// frames `valid` marks padded.
#[allow(clippy::too_many_arguments)]
pub fn denoise(
    predict: &Predict<'_>,
    schedule: &Schedule,
    update: Update,
    shape: [usize; 3],
    valid: &Tensor<2, Bool>,
    known: Option<(Tensor<3>, Tensor<3>)>,
    condition: &mut dyn FnMut(&Tensor<3>) -> Tensor<3>,
    post: &dyn Fn(Tensor<3>) -> Tensor<3>,
    noise: &dyn Fn(usize, u64) -> Tensor<3>,
) -> Tensor<3> {
    let [s, l, w] = shape;
    let frame_mask = valid.clone().float().reshape([s, l, 1]).repeat_dim(2, w);
    let mut x = noise(schedule.len(), 0) * frame_mask.clone();
    for k in (0..schedule.len()).rev() {
        if let Some((x0, mask)) = &known {
            let at_k = schedule.q_sample(x0.clone(), &vec![k; s], noise(k, 1));
            x = x.clone() * (mask.ones_like() - mask.clone()) + at_k * mask.clone();
        }
        let c = condition(&x);
        let x0_hat = post(predict(x.clone(), &vec![schedule.timesteps[k]; s], c));
        x = schedule.step(update, x0_hat, x, k, || noise(k, 2)) * frame_mask.clone();
    }
    x
}

/// The frames each slot of a round shares with the windows before, as a `[slots·S, L, W]`
/// tensor and its frame mask: slot j's samples are rows j·S … j·S + S − 1, their first
/// `known_j` frames from `start_j` of the stitched values (none when `known_j` is 0).
fn known_frames(
    stitched: &[&[Vec<f32>]],
    slots: &[(usize, usize)],
    width: usize,
    length: usize,
    device: &Device,
) -> (Tensor<3>, Tensor<3>) {
    let rows = stitched.iter().map(|s| s.len()).sum::<usize>();
    let mut x0 = vec![0f32; rows * length * width];
    let mut mask = vec![0f32; rows * length * width];
    let mut row = 0;
    for (samples, &(start, known)) in stitched.iter().zip(slots) {
        for values in samples.iter() {
            let at = row * length * width;
            x0[at..at + known * width].copy_from_slice(&values[start * width..(start + known) * width]);
            mask[at..at + known * width].fill(1.0);
            row += 1;
        }
    }
    let t = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [rows, length, width]), device);
    (t(x0), t(mask))
}

/// A sequence of `frames` frames generated in the windows of [`window_plan`]`(frames,
/// length, overlap)`, `samples` at once: `window(k, start, known)` returns window k's
/// `S·L·W` values, given the frames it shares with the windows before (the stitched values
/// so far and their mask, see [`known_frames`]) when `known > 0`; its valid frames are
/// [`stitch`]ed into each sample's `frames × width` values.
pub fn over_windows(
    frames: usize,
    length: usize,
    overlap: usize,
    samples: usize,
    width: usize,
    device: &Device,
    window: &mut dyn FnMut(usize, usize, Option<(Tensor<3>, Tensor<3>)>) -> Vec<f32>,
) -> Vec<Vec<f32>> {
    let mut out = over_windows_many(&[frames], length, overlap, samples, width, device, &mut |k, slots, known| {
        window(k, slots[0].1, known)
    });
    out.pop().expect("one sequence")
}

/// One round of [`over_windows_many`]: (round, its slots (sequence, first frame), the
/// shared frames) → the slots' values.
pub type RoundFn<'a> = dyn FnMut(usize, &[(usize, usize)], Option<(Tensor<3>, Tensor<3>)>) -> Vec<f32> + 'a;

/// [`over_windows`] of several sequences at once (`frames[i]` frames each): round k runs
/// window k of every sequence that has one as one batch. `window(k, slots, known)` gets
/// the round's slots (sequence, first frame), in order, and returns `slots·S·L·W` values
/// (slot-major, then sample); `known` holds every slot's shared frames (a zero mask where a
/// slot shares none) when any slot shares some. Returns `[sequence][sample]` values.
pub fn over_windows_many(
    frames: &[usize],
    length: usize,
    overlap: usize,
    samples: usize,
    width: usize,
    device: &Device,
    window: &mut RoundFn<'_>,
) -> Vec<Vec<Vec<f32>>> {
    let plans: Vec<Vec<(usize, usize)>> = frames.iter().map(|&n| window_plan(n, length, overlap)).collect();
    let mut stitched: Vec<Vec<Vec<f32>>> = frames.iter().map(|&n| vec![vec![0f32; n * width]; samples]).collect();
    let rounds = plans.iter().map(Vec::len).max().unwrap_or(0);
    for k in 0..rounds {
        let members: Vec<usize> = (0..frames.len()).filter(|&i| k < plans[i].len()).collect();
        let slots: Vec<(usize, usize)> = members.iter().map(|&i| (i, plans[i][k].0)).collect();
        let shared: Vec<(usize, usize)> = members.iter().map(|&i| plans[i][k]).collect();
        let known_x0 = shared.iter().any(|s| s.1 > 0).then(|| {
            let views: Vec<&[Vec<f32>]> = members.iter().map(|&i| stitched[i].as_slice()).collect();
            known_frames(&views, &shared, width, length, device)
        });
        let values = window(k, &slots, known_x0);
        for (j, &i) in members.iter().enumerate() {
            let (start, known) = plans[i][k];
            let valid_frames = (frames[i] - start).min(length);
            for (s, out) in stitched[i].iter_mut().enumerate() {
                let at = (j * samples + s) * length * width;
                stitch(out, width, &values[at..at + length * width], start, known, valid_frames);
            }
        }
    }
    stitched
}

/// Stage 1's maps of one window of `batch` (S samples of it) in natural units: the
/// denoising loop over standardised maps (`known`'s stitched frames standardised before
/// they are inpainted), the network on the standardised ψ, x̂0 gated by its own C
/// ([`Stage1::to_sample`]), the result denormalised. `S·L·W` values.
pub fn stage1_window(
    stage: &Stage1,
    predict: &Predict<'_>,
    schedule: &Schedule,
    update: Update,
    batch: &crate::learn::stage1::Stage1Batch,
    known: Option<(Tensor<3>, Tensor<3>)>,
    noise: &dyn Fn(usize, u64) -> Tensor<3>,
) -> Vec<f32> {
    let condition = stage.network_condition(batch.condition.clone());
    let known = known.map(|(x0, mask)| (stage.diffused(x0), mask));
    to_vec(stage.natural(denoise(
        predict,
        schedule,
        update,
        batch.x0.dims(),
        &batch.valid,
        known,
        &mut |_| condition.clone(),
        &|x0| stage.to_sample(x0),
        noise,
    )))
}

/// Stage 2's hands of one window of `batch` in natural units: the denoising loop over
/// standardised hands (`known`'s stitched frames standardised before they are inpainted),
/// the condition standardised with the residual of the current noisy hands in natural
/// units ([`Stage2::condition`]), the result denormalised. `S·L·198` values.
pub fn stage2_window(
    stage: &Stage2,
    predict: &Predict<'_>,
    schedule: &Schedule,
    update: Update,
    batch: &crate::learn::stage2::Stage2Batch,
    known: Option<(Tensor<3>, Tensor<3>)>,
    noise: &dyn Fn(usize, u64) -> Tensor<3>,
) -> Vec<f32> {
    let shape = batch.z.dims();
    let keep = Tensor::<2>::ones([shape[0], shape[1]], &batch.z.device());
    let known = known.map(|(x0, mask)| (stage.standardised(x0), mask));
    to_vec(stage.natural(denoise(
        predict,
        schedule,
        update,
        shape,
        &batch.valid,
        known,
        &mut |x_t| stage.condition(x_t, batch, &keep),
        &|x0| x0,
        noise,
    )))
}

fn to_vec(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

/// Stage 1's maps of one frame and hand turned into stage 2's inputs (METHOD.md §4):
/// i*(j) per point and (j*(i), w_i) per hand vertex.
fn derive(embedding: &[f32], dim: usize, contact: &[f32], embedding_map: &[f32]) -> (Vec<u16>, Vec<u16>, Vec<f32>) {
    let nearest = stage2::nearest_embedding(embedding, dim, embedding_map);
    let (correspondence, weight) = stage2::correspondence_from_maps(embedding, dim, contact, embedding_map);
    (nearest, correspondence, weight)
}

/// The ground truth's maps in stage 1's layout (frames × `[C | E_map]`, for `gt_contact`),
/// gated as stage 1 is trained: C of the present hands, `E_map = E[nearest_vertex]` where
/// C > 0.5, else 0.
pub fn ground_truth_maps(input: &SequenceInput, embedding: &[f32], dim: usize) -> Vec<f32> {
    let (n, d) = (input.frames, dim);
    let contact = input.floats(frames::CONTACT);
    let Values::U16(nearest) = &input.columns[frames::NEAREST_VERTEX].1 else { panic!("u16") };
    let present = input.present();
    let mut maps = vec![0f32; n * POINTS * (1 + d)];
    for f in 0..n {
        let row = &mut maps[f * POINTS * (1 + d)..(f + 1) * POINTS * (1 + d)];
        for q in 0..POINTS {
            if !present[2 * f + q / BPS_POINTS] {
                continue;
            }
            let c = contact[f * POINTS + q];
            row[q] = c;
            if c > 0.5 {
                let id = (nearest[f * POINTS + q] as usize).min(V - 1);
                row[POINTS + q * d..POINTS + (q + 1) * d].copy_from_slice(&embedding[id * d..(id + 1) * d]);
            }
        }
    }
    maps
}

/// Stage 2's inputs from one sample's maps (frames × `[C | E_map]`): C (0 where absent),
/// i*, j*, w per frame, and zero hands, as columns that replace the input's.
pub fn stage2_inputs(input: &SequenceInput, embedding: &[f32], dim: usize, maps: &[f32]) -> Columns {
    use rayon::prelude::*;
    let (n, d) = (input.frames, dim);
    let present = input.present();
    let per_frame: Vec<Derived> = (0..n)
        .into_par_iter()
        .map(|f| {
            let row = &maps[f * POINTS * (1 + d)..(f + 1) * POINTS * (1 + d)];
            let mut out = (vec![0f32; POINTS], vec![ABSENT; POINTS], vec![ABSENT; 2 * V], vec![0f32; 2 * V]);
            for h in 0..2 {
                if !present[2 * f + h] {
                    continue;
                }
                let c = &row[h * BPS_POINTS..(h + 1) * BPS_POINTS];
                let e = &row[POINTS + h * BPS_POINTS * d..POINTS + (h + 1) * BPS_POINTS * d];
                let (nearest, correspondence, weight) = derive(embedding, d, c, e);
                out.0[h * BPS_POINTS..(h + 1) * BPS_POINTS].copy_from_slice(c);
                out.1[h * BPS_POINTS..(h + 1) * BPS_POINTS].copy_from_slice(&nearest);
                out.2[h * V..(h + 1) * V].copy_from_slice(&correspondence);
                out.3[h * V..(h + 1) * V].copy_from_slice(&weight);
            }
            out
        })
        .collect();
    let mut columns = BTreeMap::new();
    columns.insert(
        frames::CONTACT.to_owned(),
        (POINTS, Values::F32(per_frame.iter().flat_map(|p| p.0.iter().copied()).collect())),
    );
    columns.insert(
        frames::NEAREST_VERTEX.to_owned(),
        (POINTS, Values::U16(per_frame.iter().flat_map(|p| p.1.iter().copied()).collect())),
    );
    columns.insert(
        frames::CORRESPONDENCE.to_owned(),
        (2 * V, Values::U16(per_frame.iter().flat_map(|p| p.2.iter().copied()).collect())),
    );
    columns.insert(
        frames::CORRESPONDENCE_WEIGHT.to_owned(),
        (2 * V, Values::F32(per_frame.iter().flat_map(|p| p.3.iter().copied()).collect())),
    );
    // the ground truth's hands never reach stage 2
    columns.insert(frames::HAND.to_owned(), (stage2::TARGET, Values::F32(vec![0.0; n * stage2::TARGET])));
    columns
}

/// One frame's stage-2 inputs: C, i*, j*, w.
type Derived = (Vec<f32>, Vec<u16>, Vec<u16>, Vec<f32>);

/// Both trained stages on one device.
pub struct Sampler {
    pub stage1: TrainedRun,
    pub stage2: TrainedRun,
    first: Stage1,
    second: Stage2,
    schedules: [Schedule; 2],
    overlaps: [usize; 2],
    embedding: Vec<f32>,
    dim: usize,
    pub(super) device: Device,
    pub options: SampleOptions,
}

impl Sampler {
    /// Opens both runs on `data`. Refused: a stage-1 folder that holds a stage-2 run (and
    /// the reverse), runs trained on different data (both values named), data other than
    /// theirs, steps or overlap out of range.
    pub fn open(
        stage1_dir: &Path,
        stage2_dir: &Path,
        data: &PrepData,
        device: &Device,
        options: SampleOptions,
    ) -> Result<Sampler> {
        let (r1, r2) = (run::read_record(stage1_dir)?, run::read_record(stage2_dir)?);
        for (what, a, b) in [
            ("embedding hash", &r1.data.embedding_hash, &r2.data.embedding_hash),
            ("data manifest sha256", &r1.data.manifest_sha256, &r2.data.manifest_sha256),
        ] {
            if a != b {
                return Err(RunError::Config(format!(
                    "the runs were trained on different data: stage 1 ({}) has {what} {a}, stage 2 ({}) has {b}",
                    stage1_dir.display(),
                    stage2_dir.display()
                )));
            }
        }
        if options.samples == 0 {
            return Err(RunError::Config("--samples must be at least 1".into()));
        }
        let (stage1, first) = run::open_trained::<Stage1>(stage1_dir, data, device)?;
        let (stage2, second) = run::open_trained::<Stage2>(stage2_dir, data, device)?;
        let schedule = |r: &TrainedRun| -> Result<Schedule> {
            let c = &r.record.config;
            let base = Schedule::shifted_cosine(c.diffusion_steps, c.noise_shift);
            let k = options.steps.unwrap_or(c.sample_steps);
            if k == c.diffusion_steps { Ok(base) } else { base.respaced(k).map_err(RunError::Config) }
        };
        let schedules = [schedule(&stage1)?, schedule(&stage2)?];
        let overlap = |r: &TrainedRun| -> Result<usize> {
            let l = r.record.config.window;
            let o = options.overlap.unwrap_or(l / 4);
            if o >= l {
                return Err(RunError::Config(format!("--overlap {o} must be below the window ({l} frames)")));
            }
            Ok(o)
        };
        let overlaps = [overlap(&stage1)?, overlap(&stage2)?];
        Ok(Sampler {
            stage1,
            stage2,
            first,
            second,
            schedules,
            overlaps,
            embedding: data.embedding.clone(),
            dim: data.embedding_dim,
            device: device.clone().inner(),
            options,
        })
    }

    /// What the manifest records of each run.
    pub fn run_refs(&self) -> [RunRef; 2] {
        [(&self.stage1, 0), (&self.stage2, 1)].map(|(r, s)| RunRef {
            dir: std::path::absolute(&r.dir).unwrap_or_else(|_| r.dir.clone()),
            stage: r.record.stage.clone(),
            config_hash: r.record.config_hash.clone(),
            checkpoint_step: r.step,
            model_sha256: r.model_sha256.clone(),
            steps: self.schedules[s].len(),
            window: r.record.config.window,
            overlap: self.overlaps[s],
        })
    }

    fn seeds(&self) -> Vec<u64> {
        (0..self.options.samples as u64).map(|k| self.options.seed.wrapping_add(k)).collect()
    }

    /// The noise of all samples `[S, L, W]` at (stage, window, step, purpose): each sample's
    /// [`noise::standard_normal`] keyed by (its seed, sequence, stage, window, step,
    /// purpose), the same on every device and at any thread count.
    fn noise(&self, sequence: u64, stage: u64, window: u64, shape: [usize; 2], step: usize, purpose: u64) -> Tensor<3> {
        let count = shape[0] * shape[1];
        let mut values = Vec::with_capacity(self.options.samples * count);
        for seed in self.seeds() {
            values.extend(noise::standard_normal(&[seed, sequence, stage, window, step as u64, purpose], count));
        }
        Tensor::from_data(TensorData::new(values, [self.options.samples, shape[0], shape[1]]), &self.device)
    }

    /// The noise of a round's slots `[slots·S, L, W]` (slot-major, then sample).
    #[allow(clippy::too_many_arguments)]
    fn round_noise(
        &self,
        sequences: &[u64],
        slots: &[(usize, usize)],
        stage: u64,
        round: usize,
        shape: [usize; 2],
        step: usize,
        purpose: u64,
    ) -> Tensor<3> {
        let parts: Vec<Tensor<3>> =
            slots.iter().map(|&(i, _)| self.noise(sequences[i], stage, round as u64, shape, step, purpose)).collect();
        Tensor::cat(parts, 0)
    }

    /// Stage 1's maps `[C | E_map]` of every frame of each input, per sample (frames ×
    /// 1024·(1+d)).
    fn sample_maps(&self, inputs: &[&SequenceInput], sequences: &[u64]) -> Vec<Vec<Vec<f32>>> {
        let (length, width) = (self.stage1.record.config.window, self.first.target_width());
        let s = self.options.samples;
        let frames: Vec<usize> = inputs.iter().map(|i| i.frames).collect();
        let mut stitched =
            over_windows_many(&frames, length, self.overlaps[0], s, width, &self.device, &mut |k, slots, known| {
                let windows: Vec<Window> = slots
                    .iter()
                    .flat_map(|&(i, start)| vec![inputs[i].window(start, length, &BTreeMap::new()); s])
                    .collect();
                let batch = self.first.batch(&windows, &self.device);
                stage1_window(
                    &self.first,
                    &|x, t, c| self.stage1.model.forward(x, t, c, batch.valid.clone()),
                    &self.schedules[0],
                    self.options.update,
                    &batch,
                    known,
                    &|step, purpose| self.round_noise(sequences, slots, 1, k, [length, width], step, purpose),
                )
            });
        // C clamped to [0, 1], and E_map gated again by it: the crossfade blends gated maps
        let d = self.dim;
        for out in stitched.iter_mut().flatten() {
            for row in out.chunks_exact_mut(width) {
                for q in 0..POINTS {
                    row[q] = row[q].clamp(0.0, 1.0);
                    if row[q] <= 0.5 {
                        row[POINTS + q * d..POINTS + (q + 1) * d].fill(0.0);
                    }
                }
            }
        }
        stitched
    }

    /// Every sample of one sequence, with the seconds of stage 1, the derivation of the
    /// correspondences, and stage 2.
    pub fn sample(&self, input: &SequenceInput) -> Result<(Vec<Sample>, [f64; 3])> {
        Ok(self.sample_many(&[input])?.pop().expect("one sequence"))
    }

    /// Every sample of each input, the windows of all of them run through each stage
    /// together ([`over_windows_many`]): the same values, bit for bit, as each drawn alone
    /// (every sample's noise is its own, and no product depends on the rows beside it). The
    /// seconds of each stage are shared out over the inputs by their frames.
    pub fn sample_many(&self, inputs: &[&SequenceInput]) -> Result<Vec<(Vec<Sample>, [f64; 3])>> {
        if let Some(empty) = inputs.iter().find(|i| i.frames == 0) {
            return Err(RunError::Config(format!("{}: no frames to sample", empty.id)));
        }
        let sequences: Vec<u64> = inputs.iter().map(|i| crate::sample::generated::fnv(i.id.as_bytes())).collect();
        let clock = std::time::Instant::now();
        let maps: Vec<Vec<Vec<f32>>> = if self.options.gt_contact {
            inputs.iter().map(|i| vec![ground_truth_maps(i, &self.embedding, self.dim); self.options.samples]).collect()
        } else {
            self.sample_maps(inputs, &sequences)
        };
        let stage1_seconds = clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let replaced: Vec<Vec<Columns>> = inputs
            .iter()
            .zip(&maps)
            .map(|(input, m)| m.iter().map(|m| stage2_inputs(input, &self.embedding, self.dim, m)).collect())
            .collect();
        let maps_seconds = clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let (length, width) = (self.stage2.record.config.window, stage2::TARGET);
        let s = self.options.samples;
        let frames: Vec<usize> = inputs.iter().map(|i| i.frames).collect();
        let hands =
            over_windows_many(&frames, length, self.overlaps[1], s, width, &self.device, &mut |k, slots, known| {
                let windows: Vec<Window> = slots
                    .iter()
                    .flat_map(|&(i, start)| replaced[i].iter().map(move |r| inputs[i].window(start, length, r)))
                    .collect();
                // no penetration term in sampling
                let contexts: Vec<WindowContext<'_>> = slots
                    .iter()
                    .flat_map(|&(i, _)| {
                        (0..s).map(move |_| WindowContext {
                            basis: &inputs[i].basis,
                            templates: [0, 1].map(|h| inputs[i].templates[h].as_deref()),
                            object: None,
                        })
                    })
                    .collect();
                let batch = self.second.batch(&windows, &contexts, &self.device);
                stage2_window(
                    &self.second,
                    &|x, t, c| self.stage2.model.forward(x, t, c, batch.valid.clone()),
                    &self.schedules[1],
                    self.options.update,
                    &batch,
                    known,
                    &|step, purpose| self.round_noise(&sequences, slots, 2, k, [length, width], step, purpose),
                )
            });
        let stage2_seconds = clock.elapsed().as_secs_f64();
        let total = frames.iter().sum::<usize>().max(1) as f64;
        Ok(inputs
            .iter()
            .zip(hands)
            .zip(replaced)
            .map(|((input, hands), replaced)| {
                let share = input.frames as f64 / total;
                let seconds = [stage1_seconds, maps_seconds, stage2_seconds].map(|x| x * share);
                (self.samples_of(input, hands, replaced), seconds)
            })
            .collect())
    }

    /// One input's samples from its stitched hands and its stage-2 inputs.
    fn samples_of(&self, input: &SequenceInput, hands: Vec<Vec<f32>>, replaced: Vec<Columns>) -> Vec<Sample> {
        let n = input.frames;
        let present = input.present();
        hands
            .into_iter()
            .zip(replaced)
            .zip(self.seeds())
            .enumerate()
            .map(|(k, ((mut hand, mut columns), seed))| {
                for f in 0..n {
                    for h in 0..2 {
                        if !present[2 * f + h] {
                            let at = (2 * f + h) * crate::learn::mano::HAND;
                            hand[at..at + crate::learn::mano::HAND].fill(f32::NAN);
                        }
                    }
                }
                let mut take = |name: &str| columns.remove(name).expect("derived").1;
                let (
                    Values::F32(contact),
                    Values::U16(nearest_vertex),
                    Values::U16(correspondence),
                    Values::F32(weight),
                ) = (
                    take(frames::CONTACT),
                    take(frames::NEAREST_VERTEX),
                    take(frames::CORRESPONDENCE),
                    take(frames::CORRESPONDENCE_WEIGHT),
                )
                else {
                    unreachable!("built with these types")
                };
                Sample {
                    sample: k as u32,
                    seed,
                    hand,
                    contact,
                    nearest_vertex,
                    correspondence,
                    correspondence_weight: weight,
                }
            })
            .collect()
    }
}
