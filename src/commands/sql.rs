//! `manidext sql`: SQL (DataFusion) over a prep output, a run or a generated folder.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum SqlFormat {
    Table,
    Csv,
    Json,
    Parquet,
}

#[derive(clap::Args)]
pub(crate) struct SqlArgs {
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

/// The prep output to query: `--data`, else the embedded sample's default output.
pub(crate) fn open_data(data: Option<PathBuf>, threads: usize) -> Result<pipeline::query::Dataset> {
    let dir = match data {
        Some(d) => super::location(&d)?,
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

pub(crate) fn run(args: SqlArgs) -> Result<ExitCode> {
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
