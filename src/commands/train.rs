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
    /// A run's metrics.parquet as CSV (step, loss, each term, validation loss, lr, gradient
    /// norm, steps/s, wall time), in builds without `sql` too.
    Metrics(MetricsArgs),
}

#[derive(clap::Args)]
pub(crate) struct MetricsArgs {
    /// The run folder (`train --run`; a local folder or s3://).
    #[arg(long, default_value = "out/runs/stage1")]
    run: PathBuf,
}

/// `manidext train metrics`: the run's metrics as CSV on stdout.
pub(crate) fn metrics(args: MetricsArgs) -> Result<ExitCode> {
    // read only: the one file, fetched alone from a bucket (no copy of the run)
    let path = pipeline::store::location(&args.run)?.join("metrics.parquet");
    anyhow::ensure!(
        pipeline::store::is_file(&path)?,
        "{}: no metrics.parquet (not a training run, or no checkpoint yet)",
        args.run.display()
    );
    let rows = if pipeline::store::is_remote(&path) {
        let local = std::env::temp_dir().join(format!("manidext-metrics-{}.parquet", std::process::id()));
        pipeline::store::copy(&path, &local)?;
        let rows = train::run::read_metrics(&local);
        let _ = std::fs::remove_file(&local);
        rows?
    } else {
        train::run::read_metrics(&path)?
    };
    let terms: Vec<String> =
        rows.first().map(|r| r.terms.iter().map(|(n, _)| format!("loss_{n}")).collect()).unwrap_or_default();
    outln!(
        "step,loss{}{},validation_loss,learning_rate,gradient_norm,steps_per_second,wall_seconds",
        if terms.is_empty() { "" } else { "," },
        terms.join(",")
    );
    for r in &rows {
        let t: Vec<String> = r.terms.iter().map(|(_, v)| v.to_string()).collect();
        outln!(
            "{},{}{}{},{},{},{},{},{}",
            r.step,
            r.loss,
            if t.is_empty() { "" } else { "," },
            t.join(","),
            r.validation_loss.map(|v| v.to_string()).unwrap_or_default(),
            r.learning_rate,
            r.gradient_norm,
            r.steps_per_second,
            r.wall_seconds
        );
    }
    Ok(ExitCode::SUCCESS)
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
    let data = super::location(&data)?;
    if !pipeline::store::is_file(&data.join("manifest.json"))? {
        anyhow::bail!(
            "{}: not a prep output (no manifest.json); run `manidext prep` first (the default config trains on out/sample)",
            data.display()
        );
    }
    let run = args.run.clone().unwrap_or_else(|| PathBuf::from(format!("out/runs/stage{stage}")));
    let shown = super::location(&run)?;
    // a run in a bucket is trained in a local copy, put back after every checkpoint
    // (each checkpoint's state.json after its other files)
    let output = super::Output::open(&run, !args.resume, &["state.json"])?;
    let run = output.local.clone();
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
    let mut sync_error: Option<anyhow::Error> = None;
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
            eprintln!(
                "train: stage {stage} from step {from} to {to}; data {}, run {}",
                data.display(),
                shown.display()
            );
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
            bar.println(format!("train: step {step}: checkpoint {}", path.display()));
            if sync_error.is_none()
                && let Err(e) = output.sync()
            {
                // stop at the next step (with a checkpoint, kept locally), then report
                sync_error = Some(e);
                STOP.store(true, Ordering::SeqCst);
            }
        }
        Progress::Note(n) => bar.println(format!("train: {n}")),
    })?;
    bar.finish_and_clear();
    if let Some(e) = sync_error {
        return Err(e.context(format!(
            "putting the run back into {} (the local copy is {})",
            shown.display(),
            run.display()
        )));
    }
    output.sync()?;
    outln!(
        "train: stage {stage} {} at step {} (from {}); run in {}: run.json, norm_stats.json, metrics.parquet, checkpoints/{}",
        if summary.interrupted { "stopped" } else { "finished" },
        summary.last_step,
        summary.first_step,
        shown.display(),
        summary
            .last_checkpoint
            .as_ref()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    );
    Ok(if summary.interrupted { ExitCode::from(130) } else { ExitCode::SUCCESS })
}
