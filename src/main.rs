//! `manidext`: the command line. It parses arguments, calls the libraries and prints;
//! nothing else lives here.

use anyhow::Result;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use pipeline::embed::{self, EmbedConfig};
use pipeline::formats::inspect::{InspectOptions, inspect_file};
use pipeline::geometry::geodesic::Surface;
use pipeline::hand::{HandModels, LoadOptions, SMPLX_FINGERTIPS};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

/// `print!` to stdout that ends the process quietly when the reader has gone away
/// (`manidext stats | head`), instead of panicking on the broken pipe.
fn write_stdout(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|_| out.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to stdout: {e}");
        std::process::exit(1);
    }
}

macro_rules! out {
    ($($t:tt)*) => { write_stdout(format_args!($($t)*)) };
}

macro_rules! outln {
    () => { write_stdout(format_args!("\n")) };
    ($($t:tt)*) => { write_stdout(format_args!("{}\n", format_args!($($t)*))) };
}

/// The embedded sample's files: relative to the working directory when run from the
/// repository, else next to the sources this binary was built from.
fn embedded(rel: &str) -> PathBuf {
    let local = Path::new(rel);
    if local.exists() { local.to_owned() } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(rel) }
}

fn parse_shard(text: &str) -> Result<(u64, u64)> {
    let (i, n) = text.split_once('/').ok_or_else(|| anyhow::anyhow!("--shard wants I/N, got {text:?}"))?;
    let (i, n): (u64, u64) = (i.trim().parse()?, n.trim().parse()?);
    anyhow::ensure!(n > 0 && i < n, "--shard {text}: need 0 <= I < N");
    Ok((i, n))
}

fn run_prep(args: PrepArgs) -> Result<ExitCode> {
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
    if let Some(o) = args.out {
        config.out = o;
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

/// The prep output to query: `--data`, else the embedded sample's default output.
fn open_data(data: Option<PathBuf>, threads: usize) -> Result<pipeline::query::Dataset> {
    let dir = match data {
        Some(d) => d,
        None => {
            let default = PathBuf::from("out/sample");
            if !default.join("manifest.json").is_file() {
                anyhow::bail!(
                    "no prep output at {} (the embedded sample's default); run `manidext prep` first, or give --data DIR",
                    default.display()
                );
            }
            eprintln!("using the embedded sample's prep output at {}", default.display());
            default
        }
    };
    Ok(pipeline::query::Dataset::open(&dir, threads)?)
}

fn run_sql(args: SqlArgs) -> Result<ExitCode> {
    use pipeline::query::{self, Format};
    let data = open_data(args.data, args.threads)?;
    if args.explain {
        out!("{}", data.explain(&args.query)?);
        return Ok(ExitCode::SUCCESS);
    }
    let batches = data.sql(&args.query)?;
    let text = match args.format {
        SqlFormat::Parquet => {
            let Some(out) = &args.out else { anyhow::bail!("--format parquet needs --out FILE") };
            let schema = match batches.first() {
                Some(b) => b.schema(),
                None => Arc::new(data.schema(&args.query)?),
            };
            query::write_parquet(&batches, schema, out)?;
            eprintln!("wrote {} rows to {}", batches.iter().map(|b| b.num_rows()).sum::<usize>(), out.display());
            return Ok(ExitCode::SUCCESS);
        }
        SqlFormat::Table => query::render(&batches, Format::Table)?,
        SqlFormat::Csv => query::render(&batches, Format::Csv)?,
        SqlFormat::Json => query::render(&batches, Format::Json)?,
    };
    match &args.out {
        Some(out) => {
            std::fs::write(out, text.as_bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
        }
        None if batches.iter().all(|b| b.num_rows() == 0) && args.format == SqlFormat::Table => outln!("(0 rows)"),
        None => outln!("{text}"),
    }
    Ok(ExitCode::SUCCESS)
}

fn run_stats(args: StatsArgs) -> Result<ExitCode> {
    use pipeline::query::{self, Format};
    anyhow::ensure!(matches!(args.format, SqlFormat::Table | SqlFormat::Json), "stats prints table or json");
    let started = Instant::now();
    let data = open_data(args.data, args.threads)?;
    let results = data.stats_repeated(args.repeat)?;
    if args.format == SqlFormat::Json {
        let mut report = serde_json::Map::new();
        for r in &results {
            let mut entry = serde_json::Map::new();
            entry.insert("title".into(), r.query.title.into());
            entry.insert("sql".into(), r.query.sql.into());
            entry.insert("seconds".into(), r.seconds.into());
            entry.insert("rows".into(), query::to_json(&r.batches)?);
            report.insert(r.query.name.into(), entry.into());
        }
        report.insert("total_seconds".into(), started.elapsed().as_secs_f64().into());
        outln!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    outln!("dataset statistics of {}", data.dir.display());
    for r in &results {
        outln!("\n## {} ({})", r.query.title, r.query.name);
        if args.show_sql {
            outln!("{}", r.query.sql);
        }
        if r.batches.iter().all(|b| b.num_rows() == 0) {
            outln!("(none)");
        } else {
            outln!("{}", query::render(&r.batches, Format::Table)?);
        }
        if args.timings {
            outln!("({:.3} s)", r.seconds);
        }
    }
    if args.timings {
        outln!("\ntotal {:.3} s", started.elapsed().as_secs_f64());
    }
    Ok(ExitCode::SUCCESS)
}

fn run_embed(args: EmbedArgs) -> Result<ExitCode> {
    let dir = args.hand_model.unwrap_or_else(|| embedded("data/hand_model"));
    let hands = HandModels::load_dir(&dir, &LoadOptions::default())?;
    let template = &hands.right;
    let config = EmbedConfig {
        dim: args.dim,
        sigma: args.sigma,
        steps: args.steps,
        learning_rate: args.lr,
        seed: args.seed,
        ..EmbedConfig::default()
    };
    let started = Instant::now();
    eprintln!("geodesics: all pairs on the {}-vertex template of {}", template.num_vertices(), dir.display());
    let surface = Surface::new(&template.v_template, &template.faces)?;
    let geodesic = surface.all_pairs()?;
    eprintln!("geodesics: done in {:.1} s", started.elapsed().as_secs_f64());
    let interactive = std::io::stderr().is_terminal();
    let bar = if interactive { ProgressBar::new(config.steps as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("embedding {bar:40} {pos}/{len} steps  loss {msg}  ({elapsed} / eta {eta})")
            .expect("progress template"),
    );
    let report_every = 100;
    let embedding = embed::optimise(&geodesic, template.num_vertices(), &config, report_every, |step, loss| {
        bar.set_position(step as u64);
        bar.set_message(format!("{loss:.6}"));
        if !interactive && step % 1000 == 0 {
            eprintln!("embedding: step {step}/{}, loss {loss:.6}", config.steps);
        }
    })?;
    bar.finish_and_clear();
    let quality = embed::quality(&embedding, &geodesic, config.sigma, &SMPLX_FINGERTIPS);
    let model_hash = embed::template_hash(&template.v_template, &template.faces);
    let hash = embed::write_parquet(&args.out, &embedding, &config, &model_hash)?;
    outln!("wrote {} ({} vertices × {})", args.out.display(), embedding.vertices, embedding.dim);
    outln!(
        "  final loss {:.6} after {} steps, {:.1} s in all",
        embedding.final_loss,
        config.steps,
        started.elapsed().as_secs_f64()
    );
    outln!(
        "  Spearman(embedding distance, geodesic) over {} pairs with G < 3σ: {:.4}; max fingertip Φ_emb {:.4}",
        quality.near_pairs,
        quality.spearman_near,
        quality.fingertip_max_phi
    );
    outln!("  embedding hash {hash}\n  hand template hash {model_hash}");
    Ok(ExitCode::SUCCESS)
}

#[derive(Parser)]
#[command(
    name = "manidext",
    version,
    about = "Hand-object interaction captures to sharded Parquet, and ManiDext training"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct PrepArgs {
    /// TOML config (default: data/configs/sample.toml, the embedded sample).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Only this dataset of the config.
    #[arg(long)]
    dataset: Option<String>,
    /// Replace the dataset's root folder (with --dataset, or when the config has one dataset).
    #[arg(long)]
    input: Option<PathBuf>,
    /// Folder with MANO_RIGHT / MANO_LEFT.
    #[arg(long)]
    hand_model: Option<PathBuf>,
    /// Apply the left-hand shapedirs fix (negated x; config key left_shapedirs_fix). Off by
    /// default: ARCTIC, GRAB and Text2HOI fitted their betas with the unfixed model.
    #[arg(long)]
    hand_model_fix: bool,
    /// A precomputed hand_embedding.parquet (default: computed and cached in the output).
    #[arg(long)]
    embedding: Option<PathBuf>,
    /// Output folder.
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

#[derive(clap::Args)]
struct EmbedArgs {
    /// Folder with MANO_RIGHT.pkl / MANO_LEFT.pkl (or .npz); default: the embedded stand-in.
    #[arg(long)]
    hand_model: Option<PathBuf>,
    /// Embedding width d.
    #[arg(long, default_value_t = EmbedConfig::default().dim)]
    dim: usize,
    /// σ_g in metres.
    #[arg(long, default_value_t = EmbedConfig::default().sigma)]
    sigma: f64,
    /// Adam steps (full batch).
    #[arg(long, default_value_t = EmbedConfig::default().steps)]
    steps: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = EmbedConfig::default().learning_rate)]
    lr: f64,
    /// Seed of the N(0, 1) initialisation.
    #[arg(long, default_value_t = EmbedConfig::default().seed)]
    seed: u64,
    /// Output file.
    #[arg(long, default_value = "out/sample/hand_embedding.parquet")]
    out: PathBuf,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum SqlFormat {
    Table,
    Csv,
    Json,
    Parquet,
}

#[derive(clap::Args)]
struct SqlArgs {
    /// The statement, e.g. "SELECT dataset, COUNT(*) FROM frames GROUP BY dataset".
    query: String,
    /// A prep output folder (default: out/sample, the embedded sample's).
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = SqlFormat::Table)]
    format: SqlFormat,
    /// Write the result here instead of printing it (required for parquet).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the logical and physical plans instead of running the query.
    #[arg(long)]
    explain: bool,
    /// Threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

#[derive(clap::Args)]
struct StatsArgs {
    /// A prep output folder (default: out/sample, the embedded sample's).
    #[arg(long)]
    data: Option<PathBuf>,
    /// table or json.
    #[arg(long, value_enum, default_value_t = SqlFormat::Table)]
    format: SqlFormat,
    /// Print each query before its result.
    #[arg(long)]
    show_sql: bool,
    /// Print each query's time.
    #[arg(long)]
    timings: bool,
    /// Run each query this many times and report the best time (for benchmarks).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

#[derive(Subcommand)]
enum Command {
    /// Raw sequences (ARCTIC, GRAB, HOI4D/CAMS) → sharded Parquet.
    Prep(PrepArgs),
    /// Geodesic correspondence embedding of the hand template → hand_embedding.parquet.
    Embed(EmbedArgs),
    /// SQL over a prepared dataset: tables frames, sequences, objects, hand_embedding,
    /// bps_basis, skipped; list functions list_max, list_min, list_mean, list_sum,
    /// count_above, list_argmin, list_argmax, list_at, half (see the README).
    Sql(SqlArgs),
    /// Dataset statistics report, built from SQL queries (--show-sql prints them).
    Stats(StatsArgs),
    /// Train a diffusion stage from a prep output (stage1: maps; stage2: hands).
    Train {
        #[command(subcommand)]
        stage: TrainStage,
    },
    /// Two-stage inference: maps (stage 1), then hands (stage 2), for the data's sequences
    /// or a trajectory file, into a generated folder (table `generated` for `sql`).
    Sample(SampleArgs),
    /// The paper's metrics (Pen, V-Contact, V-MPVPE, penetration rate) of a generated
    /// folder beside the data's own hands; eval.parquet and a table like the paper's Tab. 2.
    Eval(EvalArgs),
    /// One sequence (and a generated sample of it) as an MCAP file for Foxglove and Rerun,
    /// or one frame of it as a PNG.
    View(ViewArgs),
    /// Print the structure of an .npy, .npz, pickle, torch or mesh file; nothing is executed.
    Inspect {
        /// The file to look into.
        file: PathBuf,
        /// Show only the part at this path (`right.pose`, `obj.0.obj_mesh`).
        #[arg(long)]
        path: Option<String>,
        /// Levels to expand below the selected value.
        #[arg(long, default_value_t = 8)]
        depth: usize,
    },
}

#[derive(Subcommand)]
enum TrainStage {
    /// Stage 1: contact and correspondence maps on the object.
    Stage1(TrainArgs),
    /// Stage 2: hand poses with residual guidance (ManiDext and the paper's baselines).
    Stage2(TrainArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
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

fn run_train(stage: u8, args: TrainArgs) -> Result<ExitCode> {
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
    let device = train::device::open(&args.device).map_err(anyhow::Error::msg)?.autodiff();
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
        "train: stage {stage} {} at step {} (from {}); run in {}: run.json, metrics.parquet, checkpoints/{}",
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

#[derive(clap::Args)]
struct SampleArgs {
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
    /// A new object trajectory instead (see the README: "Trajectory files").
    #[arg(long, conflicts_with_all = ["sequence"])]
    trajectory: Option<PathBuf>,
    /// Respaced diffusion steps of both stages (default: each run's sample_steps).
    #[arg(long)]
    steps: Option<usize>,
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

fn run_sample(args: SampleArgs) -> Result<ExitCode> {
    use train::sample::{SampleOptions, SampleProgress, Sampler, SequenceInput};
    let data = train::data::PrepData::open(&args.data)?;
    let device = train::device::open(&args.device).map_err(anyhow::Error::msg)?.autodiff();
    let options = SampleOptions {
        steps: args.steps,
        samples: args.samples,
        seed: args.seed,
        overlap: args.overlap,
        gt_contact: args.gt_contact,
    };
    let sampler = Sampler::open(&args.stage1, &args.stage2, &data, &device, options)?;
    let inputs: Vec<SequenceInput> = match &args.trajectory {
        Some(file) => {
            anyhow::ensure!(!args.gt_contact, "--gt-contact needs the data's sequences, not a trajectory file");
            vec![train::trajectory::read(file, &data)?]
        }
        None => train::sample::choose(&data, &args.sequence, &args.split)?
            .into_iter()
            .map(|i| SequenceInput::from_data(&data, i))
            .collect::<Result<_, _>>()?,
    };
    let [r1, r2] = sampler.run_refs();
    eprintln!(
        "sample: {} sequence(s) × {} sample(s); stage 1 {} (step {}, {} steps), stage 2 {} (step {}, {} steps){}",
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
    let manifest = train::sample::generate(&sampler, &data, &inputs, &args.out, &mut |event| match event {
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

#[derive(clap::Args)]
struct EvalArgs {
    /// A generated folder (`manidext sample --out`).
    #[arg(long, default_value = "out/generated")]
    generated: PathBuf,
    /// The prep output (default: the one the generated folder names).
    #[arg(long)]
    data: Option<PathBuf>,
    /// The MANO folder (default: the one the data names).
    #[arg(long)]
    hand_model: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = EvalFormat::Table)]
    format: EvalFormat,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EvalFormat {
    Table,
    Json,
}

fn run_eval(args: EvalArgs) -> Result<ExitCode> {
    use train::eval::{EvalOptions, evaluate, summarise, table, write_scores};
    let manifest = train::generated::GeneratedManifest::read(&args.generated)?;
    let data_dir = args.data.clone().unwrap_or_else(|| manifest.data.dir.clone());
    let data = train::data::PrepData::open(&data_dir)?;
    let device = train::device::open("flex").map_err(anyhow::Error::msg)?;
    let options = EvalOptions { hand_model: args.hand_model.clone(), ..EvalOptions::default() };
    let started = Instant::now();
    let (manifest, rows) = evaluate(&args.generated, &data, &device, &options, &mut |k, n, id| {
        if k < n {
            eprintln!("eval: [{}/{n}] {id}", k + 1);
        }
    })?;
    let path = args.generated.join("eval.parquet");
    write_scores(&path, &rows)?;
    let summary = summarise(&rows);
    match args.format {
        EvalFormat::Table => {
            out!("{}", table(&summary, manifest.gt_contact));
            outln!("eval: {} rows in {} ({:.1} s)", rows.len(), path.display(), started.elapsed().as_secs_f64());
        }
        EvalFormat::Json => {
            let json: Vec<serde_json::Value> = summary
                .iter()
                .map(|(dataset, method, count, s)| {
                    serde_json::json!({
                        "dataset": dataset, "method": method, "rows": count, "frames": s.frames,
                        "pen_cm3": s.pen(), "v_contact": s.v_contact(), "v_mpvpe_cm": s.v_mpvpe(),
                        "penetration_rate": s.penetration_rate(),
                        "contact_auc": s.stage1.auc(), "prior_auc": s.prior.auc(),
                        "contact_movement": s.contact_movement().map(|v| v.0),
                        "contact_movement_std": s.contact_movement().map(|v| v.1),
                        "articulation_consistency": s.articulation_consistency().map(|v| v.0),
                        "articulation_consistency_std": s.articulation_consistency().map(|v| v.1),
                    })
                })
                .collect();
            outln!(
                "{}",
                serde_json::to_string_pretty(
                    &serde_json::json!({ "summary": json, "gt_contact": manifest.gt_contact })
                )?
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
struct ViewArgs {
    /// The sequence id (sequences.parquet), or a trajectory sequence of --generated.
    #[arg(long)]
    sequence: String,
    /// The prep output (default: the one --generated names, else the embedded sample's).
    #[arg(long)]
    data: Option<PathBuf>,
    /// A generated folder (`manidext sample --out`) made from the same data: its hands
    /// are shown beside the data's.
    #[arg(long)]
    generated: Option<PathBuf>,
    /// The generated sample to show (default: the first).
    #[arg(long, requires = "generated")]
    sample: Option<u32>,
    /// The MCAP file (default: out/view/<sequence>.mcap).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Clip frames A..B (B exclusive), A.. or one frame N.
    #[arg(long, value_parser = train::view::parse_frames)]
    frames: Option<(usize, Option<usize>)>,
    /// Root the scene in the world (default): /tf holds world → object.
    #[arg(long, conflicts_with = "object_frame")]
    world: bool,
    /// Root the scene in the object's canonical frame: /tf holds object → world.
    #[arg(long)]
    object_frame: bool,
    /// Also (or, without --out, only) draw one frame as a PNG still.
    #[arg(long)]
    png: Option<PathBuf>,
    /// The still's clip frame (default: the frame where the hands touch the object most).
    #[arg(long, requires = "png")]
    frame: Option<usize>,
    /// The still's up axis in the display frame: x, y, z, -x, -y or -z.
    #[arg(long, default_value = "z", value_parser = train::render::parse_up, requires = "png")]
    up: [f64; 3],
    /// The still's size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "960x720", value_parser = parse_size, requires = "png")]
    size: (u32, u32),
    /// The MANO folder (default: the one the data names).
    #[arg(long)]
    hand_model: Option<PathBuf>,
}

fn parse_size(text: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = text.split_once('x').ok_or_else(|| format!("{text:?} is not WIDTHxHEIGHT"))?;
    let n = |s: &str| s.parse::<u32>().map_err(|_| format!("{s:?} is not a pixel count"));
    Ok((n(w)?, n(h)?))
}

fn run_view(args: ViewArgs) -> Result<ExitCode> {
    use train::view::{Frame, ViewOptions, default_output, load_scene, write_mcap};
    let data_dir = match (&args.data, &args.generated) {
        (Some(d), _) => d.clone(),
        (None, Some(g)) => train::generated::GeneratedManifest::read(g)?.data.dir,
        (None, None) => PathBuf::from("out/sample"),
    };
    let data = train::data::PrepData::open(&data_dir)?;
    let options = ViewOptions {
        sequence: args.sequence.clone(),
        generated: args.generated.clone(),
        sample: args.sample,
        frames: args.frames,
        hand_model: args.hand_model.clone(),
    };
    let started = Instant::now();
    let scene = load_scene(&data, &options)?;
    let loaded = started.elapsed().as_secs_f64();
    let frame_mode = if args.object_frame { Frame::Object } else { Frame::World };
    let what = match &scene.generated {
        Some((sample, seed, _)) => format!(" with generated sample {sample} (seed {seed})"),
        None => String::new(),
    };
    eprintln!(
        "view: {} frames {}..{} of {}{what}, posed in {loaded:.1} s",
        scene.frames,
        scene.first,
        scene.first + scene.frames,
        scene.id
    );
    if let Some(png) = &args.png {
        let frame = match args.frame {
            Some(f) if f < scene.first || f >= scene.first + scene.frames => {
                anyhow::bail!("--frame {f}: the view has clip frames {}..{}", scene.first, scene.first + scene.frames)
            }
            f => f.map(|f| f - scene.first),
        };
        let still =
            train::render::StillOptions { frame, width: args.size.0, height: args.size.1, up: args.up, frame_mode };
        let (bytes, f) = train::render::still(&scene, &still)?;
        pipeline::prep::sink::write_atomic(png, &bytes)?;
        outln!("view: frame {} drawn to {} ({} bytes)", scene.first + f, png.display(), bytes.len());
    }
    if args.png.is_none() || args.out.is_some() {
        let out = args.out.clone().unwrap_or_else(|| default_output(&scene.id, "mcap"));
        let started = Instant::now();
        let stats = write_mcap(&scene, frame_mode, &out)?;
        let seconds = started.elapsed().as_secs_f64();
        outln!(
            "view: {} messages, {} frames into {} ({} bytes, {:.0} bytes/frame; {:.1} frames/s written)",
            stats.messages,
            stats.frames,
            out.display(),
            stats.bytes,
            stats.bytes as f64 / stats.frames.max(1) as f64,
            stats.frames as f64 / seconds.max(1e-9)
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Inspect { file, path, depth } => {
            let options = InspectOptions { max_depth: depth, ..InspectOptions::default() };
            out!("{}", inspect_file(&file, path.as_deref(), &options)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Prep(args) => run_prep(args),
        Command::Embed(args) => run_embed(args),
        Command::Sql(args) => run_sql(args),
        Command::Stats(args) => run_stats(args),
        Command::Train { stage: TrainStage::Stage1(args) } => run_train(1, args),
        Command::Train { stage: TrainStage::Stage2(args) } => run_train(2, args),
        Command::Sample(args) => run_sample(args),
        Command::Eval(args) => run_eval(args),
        Command::View(args) => run_view(args),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
