//! `manidext`: the command line. `main` parses the arguments and dispatches; each
//! subcommand's flags and glue are in `commands/` (one file each); nothing else lives here.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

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
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*)) };
}

macro_rules! outln {
    () => { $crate::write_stdout(format_args!("\n")) };
    ($($t:tt)*) => { $crate::write_stdout(format_args!("{}\n", format_args!($($t)*))) };
}

mod commands;

use commands::train::TrainStage;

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

#[derive(Subcommand)]
enum Command {
    /// Raw sequences (ARCTIC, GRAB, HOI4D/CAMS) → sharded Parquet.
    Prep(commands::prep::PrepArgs),
    /// The parts of a sharded prep (`prep --shard I/N`, N outputs) → one prep output.
    Merge(commands::merge::MergeArgs),
    /// Geodesic correspondence embedding of the hand template → hand_embedding.parquet.
    Embed(commands::embed::EmbedArgs),
    /// SQL over a prepared dataset: tables frames, sequences, objects, hand_embedding,
    /// bps_basis, skipped; list functions list_max, list_min, list_mean, list_sum,
    /// count_above, list_argmin, list_argmax, list_at, half (see the README).
    #[cfg(feature = "sql")]
    Sql(commands::sql::SqlArgs),
    /// Dataset statistics report, built from SQL queries (--show-sql prints them).
    #[cfg(feature = "sql")]
    Stats(commands::stats::StatsArgs),
    /// Train a diffusion stage from a prep output (stage1: maps; stage2: hands).
    Train {
        #[command(subcommand)]
        stage: TrainStage,
    },
    /// Two-stage inference: maps (stage 1), then hands (stage 2), for the data's sequences
    /// or a trajectory file, into a generated folder (table `generated` for `sql`).
    Sample(commands::sample::SampleArgs),
    /// The paper's metrics (Pen, V-Contact, V-MPVPE, penetration rate) of a generated
    /// folder beside the data's own hands; eval.parquet and a table like the paper's Tab. 2.
    Eval(commands::eval::EvalArgs),
    /// One sequence (and a generated sample of it) as an MCAP file for Foxglove and Rerun,
    /// or one frame of it as a PNG.
    View(commands::view::ViewArgs),
    /// Print the structure of an .npy, .npz, pickle, torch or mesh file; nothing is executed.
    Inspect(commands::inspect::InspectArgs),
}

fn run(cli: Cli) -> Result<ExitCode> {
    if matches!(cli.command, Command::Train { .. } | Command::Sample(_) | Command::Eval(_)) {
        // tensors of hundreds of MB, freed and allocated again every step
        train::run::keep_freed_memory();
    }
    match cli.command {
        Command::Inspect(args) => commands::inspect::run(args),
        Command::Prep(args) => commands::prep::run(args),
        Command::Embed(args) => commands::embed::run(args),
        Command::Merge(args) => commands::merge::run(args),
        #[cfg(feature = "sql")]
        Command::Sql(args) => commands::sql::run(args),
        #[cfg(feature = "sql")]
        Command::Stats(args) => commands::stats::run(args),
        Command::Train { stage: TrainStage::Stage1(args) } => commands::train::run(1, args),
        Command::Train { stage: TrainStage::Stage2(args) } => commands::train::run(2, args),
        Command::Train { stage: TrainStage::Metrics(args) } => commands::train::metrics(args),
        Command::Sample(args) => commands::sample::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::View(args) => commands::view::run(args),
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
