//! `manidext train stage1|stage2`: trains a diffusion stage from a prep output.

use super::embedded;
use anyhow::Result;
use clap::Subcommand;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Subcommand)]
pub(crate) enum TrainStage {
    /// Stage 1: contact and correspondence maps on the object.
    Stage1(TrainArgs),
    /// Stage 2: hand poses with residual guidance (ManiDext and the paper's baselines).
    Stage2(TrainArgs),
}

#[derive(clap::Args)]
pub(crate) struct TrainArgs {
    /// TOML config (default: data/configs/stage1.toml or stage2.toml, a tiny model on the
    /// embedded sample; data/configs/stage2_*.toml: the paper's settings and baselines).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The prep output to train from (default: the config's `data`).
    #[arg(long)]
    data: Option<PathBuf>,
    /// The run folder (default: out/runs/stage1 or out/runs/stage2).
    #[arg(long)]
    run: Option<PathBuf>,
    /// Train up to this many steps in all (default: the config's `steps`).
    #[arg(long)]
    steps: Option<u64>,
    /// Continue the run in --run from its newest complete checkpoint.
    #[arg(long)]
    resume: bool,
    /// flex (CPU, default), vulkan or cuda (builds with those features only).
    #[arg(long, default_value = "flex")]
    device: String,
}

pub(crate) fn run(stage: u8, args: TrainArgs) -> Result<ExitCode> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use train::run::{Progress, RunRequest, TrainConfig};
    let config_path = args.config.clone().unwrap_or_else(|| embedded(&format!("data/configs/stage{stage}.toml")));
    let mut config = TrainConfig::load(&config_path)?;
    if let Some(s) = args.steps {
        config.steps = s;
    }
    let data = args.data.clone().or(config.data.clone()).ok_or_else(|| {
        anyhow::anyhow!("no data: give --data DIR (a prep output) or set `data` in {}", config_path.display())
    })?;
    if !data.join("manifest.json").is_file() {
        anyhow::bail!(
            "{}: not a prep output (no manifest.json); run `manidext prep` first (the default config trains on out/sample)",
            data.display()
        );
    }
    let run = args.run.clone().unwrap_or_else(|| PathBuf::from(format!("out/runs/stage{stage}")));
    let device = train::learn::device::open(&args.device).map_err(anyhow::Error::msg)?.autodiff();
    static STOP: AtomicBool = AtomicBool::new(false);
    ctrlc::set_handler(|| {
        if STOP.swap(true, Ordering::SeqCst) {
            std::process::exit(130); // a second Ctrl-C does not wait for the checkpoint
        }
        eprintln!("\ntrain: interrupted; writing a checkpoint (Ctrl-C again to quit at once)");
    })?;
    let interactive = std::io::stderr().is_terminal();
    let bar = if interactive { ProgressBar::new(config.steps) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "stage{stage} {{bar:40}} {{pos}}/{{len}} steps  {{msg}}  ({{elapsed}} / eta {{eta}})"
        ))
        .expect("progress template"),
    );
    let mut last_line = Instant::now();
    let request = RunRequest {
        config: config.clone(),
        data: data.clone(),
        run: run.clone(),
        resume: args.resume,
        device,
        stop: &STOP,
    };
    let train = if stage == 1 { train::run::train_stage1 } else { train::run::train_stage2 };
    let summary = train(request, &mut |event| match event {
        Progress::Start { from, to } => {
            bar.set_position(from);
            eprintln!("train: stage {stage} from step {from} to {to}; data {}, run {}", data.display(), run.display());
        }
        Progress::Step { step, total, loss, steps_per_second } => {
            bar.set_position(step);
            bar.set_message(format!("loss {loss:.4}  {steps_per_second:.2} steps/s"));
            if !interactive && (last_line.elapsed().as_secs() >= 10 || step == total) {
                let eta = (total - step) as f64 / steps_per_second.max(1e-9);
                eprintln!("train: step {step}/{total}, loss {loss:.4}, {steps_per_second:.2} steps/s, eta {eta:.0} s");
                last_line = Instant::now();
            }
        }
        Progress::Validation { step, loss } => bar.println(format!("train: step {step}: validation loss {loss:.4}")),
        Progress::Checkpoint { step, path } => {
            bar.println(format!("train: step {step}: checkpoint {}", path.display()))
        }
        Progress::Note(n) => bar.println(format!("train: {n}")),
    })?;
    bar.finish_and_clear();
    outln!(
        "train: stage {stage} {} at step {} (from {}); run in {}: run.json, norm_stats.json, metrics.parquet, checkpoints/{}",
        if summary.interrupted { "stopped" } else { "finished" },
        summary.last_step,
        summary.first_step,
        run.display(),
        summary
            .last_checkpoint
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    );
    Ok(if summary.interrupted { ExitCode::from(130) } else { ExitCode::SUCCESS })
}
