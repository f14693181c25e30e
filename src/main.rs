//! `manidext`: the command line. It parses arguments, calls the libraries and prints;
//! nothing else lives here.

use anyhow::Result;
use clap::{Parser, Subcommand};
use pipeline::formats::inspect::{InspectOptions, inspect_file};
use std::path::PathBuf;
use std::process::ExitCode;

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
    /// Raw ARCTIC / GRAB / HOI4D sequences → sharded Parquet (not built yet).
    Prep,
    /// Geodesic correspondence embedding of the hand mesh (not built yet).
    Embed,
    /// SQL over a prepared dataset (not built yet).
    Sql,
    /// Dataset statistics report (not built yet).
    Stats,
    /// Train stage 1 or stage 2 (not built yet).
    Train,
    /// Sample hands for an object trajectory from a trained run (not built yet).
    Sample,
    /// Evaluate samples (Pen, V-Contact, V-MPVPE) (not built yet).
    Eval,
    /// Export a sequence to MCAP for Foxglove (not built yet).
    View,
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

fn not_built(name: &str) -> Result<ExitCode> {
    eprintln!("manidext {name}: not built yet (planned in DESIGN.md; see the open issues)");
    Ok(ExitCode::from(2))
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Inspect { file, path, depth } => {
            let options = InspectOptions { max_depth: depth, ..InspectOptions::default() };
            print!("{}", inspect_file(&file, path.as_deref(), &options)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Prep => not_built("prep"),
        Command::Embed => not_built("embed"),
        Command::Sql => not_built("sql"),
        Command::Stats => not_built("stats"),
        Command::Train => not_built("train"),
        Command::Sample => not_built("sample"),
        Command::Eval => not_built("eval"),
        Command::View => not_built("view"),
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
