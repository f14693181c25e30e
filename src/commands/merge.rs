//! `manidext merge`: the parts of a sharded prep (`prep --shard I/N`) → one prep output.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub(crate) struct MergeArgs {
    /// The parts: prep outputs of `--shard 0/N` … `--shard N-1/N`, in any order (local
    /// folders, file:// or s3:// prefixes).
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The merged output (a local folder, file:// or s3://bucket/prefix).
    #[arg(long)]
    out: PathBuf,
}

pub(crate) fn run(args: MergeArgs) -> Result<ExitCode> {
    let parts = args.parts.iter().map(|p| pipeline::store::location(p)).collect::<Result<Vec<_>, _>>()?;
    let out = pipeline::store::location(&args.out)?;
    let summary = pipeline::prep::merge::merge(&parts, &out, &mut |m| eprintln!("merge: {m}"))?;
    outln!(
        "merge: {} parts → {}: {} sequences, {} frames, {} shards ({:.1} MB); {:.2} s",
        summary.parts,
        out.display(),
        summary.sequences,
        summary.frames,
        summary.shards,
        summary.bytes as f64 / 1e6,
        summary.seconds
    );
    Ok(ExitCode::SUCCESS)
}
