//! `manidext prep`: raw sequences → sharded Parquet (`pipeline::prep`).

use super::embedded;
use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args)]
pub(crate) struct PrepArgs {
    /// TOML config (default: data/configs/sample.toml, the embedded sample).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Only this dataset of the config.
    #[arg(long)]
    dataset: Option<String>,
    /// Replace the dataset's root folder (with --dataset, or when the config has one
    /// dataset). An s3:// prefix is mirrored into the local cache first (MANIDEXT_CACHE).
    #[arg(long)]
    input: Option<PathBuf>,
    /// Folder with MANO_RIGHT / MANO_LEFT (s3:// is mirrored into the local cache first).
    #[arg(long)]
    hand_model: Option<PathBuf>,
    /// Apply the left-hand shapedirs fix (negated x; config key left_shapedirs_fix). Off by
    /// default: ARCTIC, GRAB and Text2HOI fitted their betas with the unfixed model.
    #[arg(long)]
    hand_model_fix: bool,
    /// A precomputed hand_embedding.parquet (default: computed and cached in the output).
    #[arg(long)]
    embedding: Option<PathBuf>,
    /// The hand representation of the correspondence maps: geodesic (the paper's
    /// embedding), parts or vertex (Tab. 3's alternatives; config key correspondence).
    #[arg(long)]
    correspondence: Option<String>,
    /// The frame of the hands and the condition: object (the paper's object-centric frame)
    /// or world (Tab. 3's World Coord; config key frame).
    #[arg(long)]
    frame: Option<String>,
    /// Output folder, file:// or s3://bucket/prefix (default: the config's `out`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (0: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Only a stable hash-based subset of the sequences: I/N.
    #[arg(long)]
    shard: Option<String>,
    /// Keep the verified shards of an interrupted run and redo the rest.
    #[arg(long)]
    resume: bool,
    /// Skip bad sequences (listed in the manifest) instead of stopping; exit non-zero.
    #[arg(long)]
    keep_going: bool,
}

fn parse_shard(text: &str) -> Result<(u64, u64)> {
    let (i, n) = text.split_once('/').ok_or_else(|| anyhow::anyhow!("--shard wants I/N, got {text:?}"))?;
    let (i, n): (u64, u64) = (i.trim().parse()?, n.trim().parse()?);
    anyhow::ensure!(n > 0 && i < n, "--shard {text}: need 0 <= I < N");
    Ok((i, n))
}

pub(crate) fn run(args: PrepArgs) -> Result<ExitCode> {
    use pipeline::prep::config::PrepConfig;
    use pipeline::prep::job::{self, Progress, RunOptions};
    let config_path = args.config.clone().unwrap_or_else(|| embedded("data/configs/sample.toml"));
    let mut config = PrepConfig::load(&config_path).map_err(anyhow::Error::msg)?;
    if let Some(d) = &args.dataset {
        config.datasets.retain(|c| &c.name == d);
        if config.datasets.is_empty() {
            // a dataset the config does not list: its defaults, at the given root
            let Some(input) = &args.input else {
                anyhow::bail!("dataset {d:?} is not in {} (give its folder with --input)", config_path.display());
            };
            config.datasets.push(pipeline::prep::config::DatasetConfig::new(d, input.clone()));
        }
    }
    if let Some(input) = args.input {
        anyhow::ensure!(config.datasets.len() == 1, "--input needs exactly one dataset (use --dataset)");
        config.datasets[0].root = input;
    }
    if let Some(h) = args.hand_model {
        config.hand_model = h;
    }
    if args.hand_model_fix {
        config.left_shapedirs_fix = true;
    }
    if let Some(e) = args.embedding {
        config.embedding = Some(e);
    }
    if let Some(f) = &args.frame {
        config.frame = pipeline::stages::canon::Frame::parse(f).map_err(anyhow::Error::msg)?;
    }
    if let Some(c) = &args.correspondence {
        config.correspondence = pipeline::embed::Correspondence::parse(c).map_err(anyhow::Error::msg)?;
    }
    if let Some(o) = args.out {
        config.out = o;
    }
    config.out = super::location(&config.out)?;
    // raw inputs in a bucket: mirrored into the local cache, read from there (the
    // dataset readers open files by path)
    let mirror = |p: &std::path::Path| -> Result<PathBuf> {
        let p = super::location(p)?;
        if !pipeline::store::is_remote(&p) {
            return Ok(p);
        }
        let (local, fetched) = pipeline::store::mirror(&p)?;
        eprintln!("prep: {} mirrored to {} ({fetched} objects fetched)", p.display(), local.display());
        Ok(local)
    };
    for d in &mut config.datasets {
        d.root = mirror(&d.root)?;
    }
    config.hand_model = mirror(&config.hand_model)?;
    if let Some(e) = &config.embedding {
        config.embedding = Some(super::location(e)?);
    }
    if let Some(j) = args.jobs {
        config.jobs = j;
    }
    let options = RunOptions {
        resume: args.resume,
        keep_going: args.keep_going,
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
    };
    let interactive = std::io::stderr().is_terminal();
    let bar = ProgressBar::hidden();
    // frames/s counts from the first sequence, not from the embedding computation before it
    let mut started = Instant::now();
    let mut frames_done = 0u64;
    let mut done = 0usize;
    let mut total = 0usize;
    let summary = job::run(&config, &options, &mut |event| match event {
        Progress::Start { sequences, .. } => {
            total = sequences;
            started = Instant::now();
            if interactive {
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
                bar.set_length(sequences as u64);
                bar.set_style(
                    ProgressStyle::with_template("prep {bar:30} {pos}/{len} sequences  {msg}  ({elapsed} / eta {eta})")
                        .expect("template"),
                );
            }
        }
        Progress::Note(text) => bar.suspend(|| eprintln!("prep: {text}")),
        Progress::Sequence { id, frames, kept } => {
            done += 1;
            frames_done += frames;
            let rate = frames_done as f64 / started.elapsed().as_secs_f64().max(1e-9);
            bar.set_position(done as u64);
            bar.set_message(format!("{frames_done} frames, {rate:.0} frames/s"));
            if !interactive {
                eprintln!(
                    "prep: [{done}/{total}] {id}: {frames} frames{}, {rate:.0} frames/s",
                    if kept { "" } else { " (skipped)" }
                );
            }
        }
    })?;
    bar.finish_and_clear();
    outln!(
        "prep: {} of {} sequences kept ({} clipped), {} skipped; {} frames in, {} frames out; {:.1} MB of shards in {}; {:.1} s",
        summary.kept,
        summary.sequences_total,
        summary.clipped,
        summary.skipped.len(),
        summary.frames_in,
        summary.frames_out,
        summary.bytes as f64 / 1e6,
        config.out.display(),
        summary.seconds
    );
    for (dataset, [agree, compared]) in &summary.contact_agreement {
        outln!(
            "prep: {dataset}: the dataset's contact labels agree with the geometric contact on {agree} of {compared} \
             frames ({:.1}%)",
            100.0 * *agree as f64 / (*compared).max(1) as f64
        );
    }
    for note in &summary.notes {
        outln!("prep: note: {note}");
    }
    if summary.resumed_shards > 0 {
        outln!("prep: resumed with {} verified shard(s) kept", summary.resumed_shards);
    }
    for s in &summary.skipped {
        outln!("  skipped {}: {}", s.id, s.reason);
    }
    let failed = summary.skipped.iter().any(|s| s.reason != "no frame in contact");
    Ok(if failed { ExitCode::from(3) } else { ExitCode::SUCCESS })
}
