//! `manidext inspect`: the structure of an .npy, .npz, pickle, torch or mesh file.

use anyhow::Result;
use pipeline::formats::inspect::{InspectOptions, inspect_file};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub(crate) struct InspectArgs {
    /// The file to look into.
    file: PathBuf,
    /// Show only the part at this path (`right.pose`, `obj.0.obj_mesh`).
    #[arg(long)]
    path: Option<String>,
    /// Levels to expand below the selected value.
    #[arg(long, default_value_t = 8)]
    depth: usize,
}

pub(crate) fn run(args: InspectArgs) -> Result<ExitCode> {
    let options = InspectOptions { max_depth: args.depth, ..InspectOptions::default() };
    out!("{}", inspect_file(&args.file, args.path.as_deref(), &options)?);
    Ok(ExitCode::SUCCESS)
}
