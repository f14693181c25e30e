//! What the loop needs of a stage ([`Stage`]: its model widths, its loss on a batch of
//! windows, its λ and its normalisation statistics), for stage 1 and stage 2.

use super::config::TrainConfig;
use super::{Result, RunError, bad};
use crate::data::PrepData;
use crate::data::Window;
use crate::learn::diffusion::Schedule;
use crate::learn::model::Denoiser;
use crate::learn::noise;
use crate::learn::normalise::{Accumulator, SegmentSpec, Statistics};
use crate::learn::stage1::{self, Stage1, Stage1Weights};
use crate::learn::stage2::{self, Stage2};
use burn::tensor::{Device, Tensor, TensorData};
use pipeline::geometry::rng::SplitMix64;

/// What one optimiser step measured.
#[derive(Clone, Debug)]
pub struct StepOutcome {
    pub total: f64,
    /// The stage's terms, in [`Stage::TERMS`] order.
    pub terms: Vec<f64>,
    pub gradient_norm: f64,
}

/// What the loop needs of a stage: its columns, its loss terms and their λ, its denoiser's
/// widths, its loss on a batch of windows and how it takes and uses its normalisation
/// statistics.
pub trait Stage: Sized + Sync {
    const NAME: &'static str;
    const TERMS: &'static [&'static str];
    const COLUMNS: &'static [&'static str];
    /// The stage's constants on `device`, from the data and the config.
    fn open(data: &PrepData, config: &TrainConfig, device: &Device) -> Result<Self>;
    /// Values per frame of the diffused target and of the condition.
    fn widths(&self) -> (usize, usize);
    /// The step from which a run of `steps` counts its penetration term (stage 2).
    fn penetration_from(&self, _steps: u64) -> Option<u64> {
        None
    }
    /// λ of each of [`Stage::TERMS`].
    fn weights(config: &TrainConfig) -> Vec<f64>;
    /// The passes of the normalisation statistics over the train split's windows, each
    /// over at most so many windows (None: all).
    const STATISTICS_PASSES: &'static [Option<usize>];
    /// How the target and the condition are standardised.
    fn statistic_specs(&self) -> (Vec<SegmentSpec>, Vec<SegmentSpec>);
    /// Adds a batch of windows to the statistics in pass `pass`; `key`: the index of its
    /// first window in the statistics' order (for what the pass draws).
    #[allow(clippy::too_many_arguments)]
    fn accumulate(
        &self,
        pass: usize,
        acc: &mut Accumulator,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        key: u64,
        device: &Device,
    );
    /// Standardises with `stats` from now on.
    fn set_statistics(&mut self, stats: &Statistics, device: &Device) -> std::result::Result<(), String>;
    /// The total and the terms on `windows` at steps `t`, the diffusion noise
    /// [`noise::standard_normal`] of `noise_key`, the dropout masks
    /// [`noise::DropoutMasks`] of the same key (on the autodiff device only). `augment`: the step's counter generator for augmentation, None in validation.
    #[allow(clippy::too_many_arguments)]
    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        augment: Option<&mut SplitMix64>,
        step: u64,
        noise_key: &[u64],
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>);
    /// One of a training step's fixed parts ([`Stage::split`]).
    type Part: Send + Sync;
    /// A training step's batch as `parts` fixed parts of consecutive windows
    /// ([`part_ranges`]) whose totals, terms and gradients add up to the whole batch's
    /// (each part's terms are normalised by the whole batch's counts; its diffusion noise is
    /// the whole batch's at its windows; its dropout masks are keyed by (`noise_key`, part)),
    /// for [`Stage::part_loss`]. None: the stage computes its step whole ([`Stage::loss`]).
    #[allow(clippy::too_many_arguments)]
    fn split(
        &self,
        windows: &[Window],
        t: &[usize],
        noise_key: &[u64],
        config: &TrainConfig,
        device: &Device,
        parts: usize,
    ) -> Option<Vec<Self::Part>>;
    /// The total and the terms of one part of [`Stage::split`].
    fn part_loss(&self, model: &Denoiser, part: &Self::Part, schedule: &Schedule) -> (Tensor<1>, Vec<Tensor<1>>);
}

/// The windows of `parts` fixed parts of a batch of `windows`: consecutive, in order, their
/// sizes differing by at most one (no more parts than windows).
pub fn part_ranges(windows: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, windows.max(1));
    (0..parts).map(|k| k * windows / parts..(k + 1) * windows / parts).collect()
}

/// A part of a stage-1 step: its windows' tensors (the whole batch's counts), their steps t,
/// their diffusion noise and the part's dropout key.
pub struct Stage1Part {
    batch: stage1::Stage1Batch,
    t: Vec<usize>,
    noise: Tensor<3>,
    dropout_key: Vec<u64>,
    weights: Stage1Weights,
}

impl Stage for Stage1 {
    const NAME: &'static str = "stage1";
    const TERMS: &'static [&'static str] = &["contact", "embedding"];
    const COLUMNS: &'static [&'static str] = &stage1::COLUMNS;

    fn open(data: &PrepData, config: &TrainConfig, device: &Device) -> Result<Self> {
        Ok(Stage1::new(&data.embedding, data.embedding_dim, device)
            .with_frame(data.identity.frame)
            .with_motion_scale(config.motion_scale))
    }

    fn widths(&self) -> (usize, usize) {
        (self.target_width(), stage1::CONDITION)
    }

    fn weights(config: &TrainConfig) -> Vec<f64> {
        vec![config.loss.contact, config.loss.embedding]
    }

    const STATISTICS_PASSES: &'static [Option<usize>] = &[None];

    fn statistic_specs(&self) -> (Vec<SegmentSpec>, Vec<SegmentSpec>) {
        Stage1::statistic_specs(self)
    }

    fn accumulate(
        &self,
        _pass: usize,
        acc: &mut Accumulator,
        windows: &[Window],
        _data: &PrepData,
        _schedule: &Schedule,
        _key: u64,
        device: &Device,
    ) {
        Stage1::accumulate(self, acc, windows, device)
    }

    fn set_statistics(&mut self, stats: &Statistics, device: &Device) -> std::result::Result<(), String> {
        Stage1::set_statistics(self, stats, device)
    }

    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        _data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        _augment: Option<&mut SplitMix64>,
        _step: u64,
        noise_key: &[u64],
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>) {
        let weights = stage1_weights(config);
        let tensors = self.batch(windows, device);
        let noise = noise::standard_normal_tensor(tensors.x0.dims(), noise_key, device);
        let loss = stage1::training_loss(model, self, &tensors, schedule, t, noise, noise_key, &weights);
        (loss.total, vec![loss.contact, loss.embedding])
    }

    type Part = Stage1Part;

    fn split(
        &self,
        windows: &[Window],
        t: &[usize],
        noise_key: &[u64],
        config: &TrainConfig,
        device: &Device,
        parts: usize,
    ) -> Option<Vec<Stage1Part>> {
        let ranges = part_ranges(windows.len(), parts);
        let batches: Vec<_> = ranges.iter().map(|r| self.batch(&windows[r.clone()], device)).collect();
        // the terms are means over the whole batch's points and touches
        let points = batches.iter().map(|b| b.points).sum::<f64>();
        let touches = batches.iter().map(|b| b.touches).sum::<f64>();
        let [_, length, width] = batches[0].x0.dims();
        let per_window = length * width;
        // the whole batch's noise, cut at the parts' windows (the last part first: each
        // split_off moves only the tail; the first part keeps the buffer, shrunk)
        let mut noise = noise::standard_normal(noise_key, windows.len() * per_window);
        let mut noises: Vec<Vec<f32>> =
            ranges[1..].iter().rev().map(|r| noise.split_off(r.start * per_window)).collect();
        noise.shrink_to_fit();
        noises.push(noise);
        noises.reverse();
        let weights = stage1_weights(config);
        Some(
            ranges
                .iter()
                .zip(batches)
                .zip(noises)
                .enumerate()
                .map(|(k, ((r, batch), noise))| {
                    let shape = [r.len(), length, width];
                    let mut dropout_key = noise_key.to_vec();
                    dropout_key.push(k as u64);
                    Stage1Part {
                        batch: stage1::Stage1Batch { points, touches, ..batch },
                        t: t[r.clone()].to_vec(),
                        noise: Tensor::from_data(TensorData::new(noise, shape), device),
                        dropout_key,
                        weights: weights.clone(),
                    }
                })
                .collect(),
        )
    }

    fn part_loss(&self, model: &Denoiser, part: &Stage1Part, schedule: &Schedule) -> (Tensor<1>, Vec<Tensor<1>>) {
        let loss = stage1::training_loss(
            model,
            self,
            &part.batch,
            schedule,
            &part.t,
            part.noise.clone(),
            &part.dropout_key,
            &part.weights,
        );
        (loss.total, vec![loss.contact, loss.embedding])
    }
}

fn stage1_weights(config: &TrainConfig) -> Stage1Weights {
    Stage1Weights::new().with_contact(config.loss.contact).with_embedding(config.loss.embedding)
}

/// Loads the hand model a prep output was made with: `config.hand_model`, else the path in
/// its manifest; refused unless its content hash (with the manifest's left-hand fix) is the
/// manifest's.
pub fn hand_model_of(data: &PrepData, config: &TrainConfig) -> Result<pipeline::hand::HandModels> {
    let dir = config.hand_model.clone().unwrap_or_else(|| data.manifest.config.hand_model.clone());
    let options =
        pipeline::hand::LoadOptions { side: None, fix_left_shapedirs: data.manifest.config.left_shapedirs_fix };
    let models = pipeline::hand::HandModels::load_dir(&dir, &options).map_err(|e| {
        bad(
            &dir,
            format!("{e} (stage 2 needs the hand model the data was prepared with: set hand_model in the config)"),
        )
    })?;
    let hash = models.content_hash();
    if hash != data.manifest.hand_model_hash {
        return Err(bad(
            &dir,
            format!(
                "hand model hash {hash}, but {} was prepared with {}: give the same MANO files (and left-hand fix)",
                data.dir.display(),
                data.manifest.hand_model_hash
            ),
        ));
    }
    Ok(models)
}

impl Stage for Stage2 {
    const NAME: &'static str = "stage2";
    const TERMS: &'static [&'static str] = &stage2::TERMS;
    const COLUMNS: &'static [&'static str] = &stage2::COLUMNS;

    fn open(data: &PrepData, config: &TrainConfig, device: &Device) -> Result<Self> {
        let models = hand_model_of(data, config)?;
        let mano = |m: &pipeline::hand::ManoModel| {
            crate::learn::mano::Mano::new(m, pipeline::hand::SMPLX_FINGERTIPS, device).map_err(RunError::Config)
        };
        let mano = [mano(&models.left)?, mano(&models.right)?];
        if data.identity.correspondence.is_geodesic() {
            stage2::distinct_rows(&data.embedding, data.embedding_dim)
                .map_err(|m| bad(&data.dir.join("hand_embedding.parquet"), m))?;
        }
        Stage2::new(
            config.stage2.clone(),
            &data.embedding,
            data.embedding_dim,
            mano,
            data.manifest.config.contact_sigma,
            device,
        )
        .map_err(RunError::Config)
        .and_then(|stage| {
            let stage =
                stage.with_objects(crate::data::objects::read_objects(&data.dir)?).with_frame(data.identity.frame);
            // every sequence's object has its surface points, or the penetration term
            // would skip its hands in silence
            if let Some(s) = data.sequences.iter().find(|s| !stage.has_object(&s.dataset, &s.object)) {
                return Err(bad(
                    &data.dir.join("objects.parquet"),
                    format!("no object {}/{} (of {}): the penetration term needs its mesh", s.dataset, s.object, s.id),
                ));
            }
            Ok(stage)
        })
    }

    fn penetration_from(&self, steps: u64) -> Option<u64> {
        Some(self.config.pen_start_step(steps))
    }

    fn widths(&self) -> (usize, usize) {
        (stage2::TARGET, self.condition_width())
    }

    fn weights(config: &TrainConfig) -> Vec<f64> {
        config.stage2.loss.as_array().to_vec()
    }

    const STATISTICS_PASSES: &'static [Option<usize>] = &[None, Some(stage2::RESIDUAL_STATISTICS_WINDOWS)];

    fn statistic_specs(&self) -> (Vec<SegmentSpec>, Vec<SegmentSpec>) {
        Stage2::statistic_specs(self)
    }

    fn accumulate(
        &self,
        pass: usize,
        acc: &mut Accumulator,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        key: u64,
        device: &Device,
    ) {
        let contexts = stage2::contexts(data, windows);
        let batch = self.batch(windows, &contexts, device);
        Stage2::accumulate(self, pass, acc, &batch, schedule, key)
    }

    fn set_statistics(&mut self, stats: &Statistics, device: &Device) -> std::result::Result<(), String> {
        Stage2::set_statistics(self, stats, device)
    }

    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        augment: Option<&mut SplitMix64>,
        step: u64,
        noise_key: &[u64],
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>) {
        let contexts = stage2::contexts(data, windows);
        let batch = self.batch(windows, &contexts, device);
        let [b, l, _] = batch.z.dims();
        let keep = match augment {
            Some(rng) => stage2::masking(rng, b, l, self.config.mask_sample, self.config.mask_frame),
            None => vec![1.0; b * l],
        };
        let keep = Tensor::<2>::from_data(burn::tensor::TensorData::new(keep, [b, l]), device);
        let noise = noise::standard_normal_tensor(batch.z.dims(), noise_key, device);
        let frame_mask = batch.valid.clone().float().reshape([b, l, 1]).repeat_dim(2, stage2::TARGET);
        let z_t = schedule.q_sample(self.diffused(&batch), t, noise) * frame_mask;
        let condition = self.condition(&z_t, &batch, &keep);
        let output = model.forward_train(z_t, &schedule.timesteps_of(t), condition, batch.valid.clone(), noise_key);
        let penetration = step >= self.config.pen_start_step(config.steps);
        // the losses in natural units
        let loss = self.output_loss(output, &batch, penetration);
        (loss.total, loss.terms)
    }

    /// Stage 2 computes its step whole (a split of its terms is not written).
    type Part = std::convert::Infallible;

    fn split(
        &self,
        _windows: &[Window],
        _t: &[usize],
        _noise_key: &[u64],
        _config: &TrainConfig,
        _device: &Device,
        _parts: usize,
    ) -> Option<Vec<Self::Part>> {
        None
    }

    fn part_loss(&self, _model: &Denoiser, part: &Self::Part, _schedule: &Schedule) -> (Tensor<1>, Vec<Tensor<1>>) {
        match *part {}
    }
}

#[cfg(test)]
mod tests {
    use super::part_ranges;

    #[test]
    fn parts_cover_the_batch_in_order_with_sizes_within_one() {
        assert_eq!(part_ranges(32, 2), vec![0..16, 16..32]);
        assert_eq!(part_ranges(3, 2), vec![0..1, 1..3]);
        assert_eq!(part_ranges(2, 5), vec![0..1, 1..2], "no more parts than windows");
        assert_eq!(part_ranges(7, 1), vec![0..7]);
        for windows in 1..40 {
            for parts in 1..6 {
                let ranges = part_ranges(windows, parts);
                assert_eq!(ranges.len(), parts.min(windows));
                assert_eq!(ranges[0].start, 0);
                assert_eq!(ranges.last().unwrap().end, windows);
                assert!(ranges.windows(2).all(|w| w[0].end == w[1].start));
                let sizes: Vec<usize> = ranges.iter().map(|r| r.len()).collect();
                assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1, "{sizes:?}");
            }
        }
    }
}
