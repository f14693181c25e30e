//! `manidext sample`: two-stage inference into a generated folder.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub(crate) struct SampleArgs {
    /// The stage-1 run folder (maps).
    #[arg(long, default_value = "out/runs/stage1")]
    stage1: PathBuf,
    /// The stage-2 run folder (hands).
    #[arg(long, default_value = "out/runs/stage2")]
    stage2: PathBuf,
    /// The prep output both runs were trained on.
    #[arg(long, default_value = "out/sample")]
    data: PathBuf,
    /// Sequences to sample (default: every sequence of --split).
    #[arg(long, num_args = 1..)]
    sequence: Vec<String>,
    #[arg(long, default_value = "test")]
    split: String,
    /// Clips of this many frames instead of whole sequences (the paper's test protocol: 120),
    /// each its own generated sequence `id@start`, scored by eval against its own frames.
    #[arg(long, conflicts_with_all = ["trajectory"])]
    clip: Option<usize>,
    /// Frames from one clip's start to the next's (default: half a clip; the paper's 60).
    #[arg(long, requires = "clip")]
    clip_stride: Option<usize>,
    /// At most this many clips, spread evenly over all of them in order (default: all).
    #[arg(long, requires = "clip")]
    clips: Option<usize>,
    /// New object trajectories instead, one file each (docs/cli.md, "Trajectory files").
    #[arg(long, num_args = 1.., conflicts_with_all = ["sequence"])]
    trajectory: Vec<PathBuf>,
    /// Respaced diffusion steps of both stages (default: each run's sample_steps).
    #[arg(long)]
    steps: Option<usize>,
    /// The denoising step of both stages: ddpm (the ancestral posterior step, as trained
    /// and as in the paper) or ddim (deterministic at --eta 0: few steps, e.g. --steps 10).
    #[arg(long, default_value = "ddpm", value_parser = ["ddpm", "ddim"])]
    sampler: String,
    /// DDIM's noise scale η (0: deterministic; 1: DDPM's posterior variance).
    #[arg(long, default_value_t = 0.0)]
    eta: f64,
    /// At most this many windows per denoiser call: the windows of several sequences run
    /// together (faster for many short sequences; the values do not depend on it).
    #[arg(long, default_value_t = train::sample::BATCH)]
    batch: usize,
    /// Samples per sequence; sample k uses seed --seed + k.
    #[arg(long, default_value_t = 1)]
    samples: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames shared by consecutive windows of a long sequence (default: a quarter window).
    #[arg(long)]
    overlap: Option<usize>,
    /// Stage 2 from the ground truth's contact and embedding maps (for V-MPVPE).
    #[arg(long)]
    gt_contact: bool,
    /// The generated folder.
    #[arg(long, default_value = "out/generated")]
    out: PathBuf,
    /// flex (CPU, default), vulkan or cuda (builds with those features only).
    #[arg(long, default_value = "flex")]
    device: String,
}

pub(crate) fn run(args: SampleArgs) -> Result<ExitCode> {
    use train::sample::{SampleOptions, SampleProgress, Sampler, SequenceInput};
    let data = train::data::PrepData::open(&super::location(&args.data)?)?;
    // folders in a bucket: worked on through local copies (the runs only read); the
    // generated folder goes back into the bucket at the end, generated.json last
    let stage1 = super::Output::open(&args.stage1, false, &[])?.local;
    let stage2 = super::Output::open(&args.stage2, false, &[])?.local;
    let output = super::Output::open(&args.out, false, &["generated.json"])?;
    let out = output.local.clone();
    let device = train::learn::device::open(&args.device).map_err(anyhow::Error::msg)?.autodiff();
    let update = match args.sampler.as_str() {
        "ddim" => {
            anyhow::ensure!(
                args.eta.is_finite() && args.eta >= 0.0,
                "--eta must be a finite number of at least 0, not {}",
                args.eta
            );
            train::learn::diffusion::Update::Ddim { eta: args.eta }
        }
        _ => {
            anyhow::ensure!(args.eta == 0.0, "--eta is DDIM's: give --sampler ddim with it");
            train::learn::diffusion::Update::Ddpm
        }
    };
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    let options = SampleOptions {
        batch: args.batch,
        update,
        steps: args.steps,
        samples: args.samples,
        seed: args.seed,
        overlap: args.overlap,
        gt_contact: args.gt_contact,
    };
    let sampler = Sampler::open(&stage1, &stage2, &data, &device, options)?;
    let inputs: Vec<SequenceInput> = if args.trajectory.is_empty() {
        let chosen = train::sample::choose(&data, &args.sequence, &args.split)?;
        match args.clip {
            None => chosen.into_iter().map(|i| SequenceInput::from_data(&data, i)).collect::<Result<_, _>>()?,
            Some(length) => {
                anyhow::ensure!(length > 0, "--clip must be at least one frame");
                let stride = args.clip_stride.unwrap_or(length.div_ceil(2));
                anyhow::ensure!(stride > 0, "--clip-stride must be at least one frame");
                // the clips from the sequences' frame counts; only the sequences that give a
                // chosen clip are decoded, each once (the clips come in sequence order)
                let all: Vec<(usize, usize)> = chosen
                    .iter()
                    .flat_map(|&i| {
                        train::sample::clip_starts(data.sequences[i].frames, length, stride)
                            .into_iter()
                            .map(move |a| (i, a))
                    })
                    .collect();
                let picked = train::sample::spread(&all, args.clips.unwrap_or(0));
                eprintln!(
                    "sample: {} of {} clips of {length} frames, stride {stride}, from {} sequence(s)",
                    picked.len(),
                    all.len(),
                    chosen.len()
                );
                let mut clips = Vec::with_capacity(picked.len());
                let mut whole: Option<SequenceInput> = None;
                for (i, start) in picked {
                    if whole.as_ref().is_none_or(|w| w.id != data.sequences[i].id) {
                        whole = Some(SequenceInput::from_data(&data, i)?);
                    }
                    clips.extend(whole.as_ref().map(|w| w.clip(start, length)));
                }
                clips
            }
        }
    } else {
        anyhow::ensure!(!args.gt_contact, "--gt-contact needs the data's sequences, not a trajectory file");
        let mut inputs = Vec::with_capacity(args.trajectory.len());
        for file in &args.trajectory {
            let input = train::sample::trajectory::read(file, &data)?;
            for problem in input.mesh.iter().flat_map(|m| &m.1) {
                eprintln!("sample: warning: {problem}: {}", train::sample::mesh::OPEN);
            }
            if let Some(other) = inputs.iter().position(|i: &SequenceInput| i.id == input.id) {
                anyhow::bail!(
                    "{} and {} both give the sequence id {:?}: set `id = ...` in one of them",
                    args.trajectory[other].display(),
                    file.display(),
                    input.id
                );
            }
            inputs.push(input);
        }
        inputs
    };
    let [r1, r2] = sampler.run_refs();
    eprintln!(
        "sample: {} sequence(s) × {} sample(s), {update}; stage 1 {} (step {}, {} steps), stage 2 {} (step {}, {} steps){}",
        inputs.len(),
        args.samples,
        r1.dir.display(),
        r1.checkpoint_step,
        r1.steps,
        r2.dir.display(),
        r2.checkpoint_step,
        r2.steps,
        if args.gt_contact { "; stage 2 from the ground truth's maps" } else { "" }
    );
    let manifest = train::sample::generate(&sampler, &data, &inputs, &out, &mut |event| match event {
        SampleProgress::Sequence { index, total, id, frames, kept, seconds } => {
            if kept {
                eprintln!("sample: [{}/{total}] {id}: kept (already generated)", index + 1);
            } else {
                let all = seconds.iter().sum::<f64>();
                eprintln!(
                    "sample: [{}/{total}] {id}: {frames} frames × {}, {all:.1} s (stage 1 {:.1} s, maps {:.1} s, stage 2 {:.1} s)",
                    index + 1,
                    args.samples,
                    seconds[0],
                    seconds[1],
                    seconds[2]
                );
            }
        }
    })?;
    output.sync()?;
    let [f1, f2, all] = manifest.speed.fps();
    if manifest.speed.frames > 0 {
        outln!(
            "sample: {} frames in {} sequence(s) into {}; {:.1} frames/s (stage 1 {:.1}, stage 2 {:.1}) on {}",
            manifest.speed.frames,
            manifest.sequences.len(),
            args.out.display(),
            all,
            f1,
            f2,
            args.device
        );
    } else {
        outln!("sample: every sequence was already in {}", args.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
