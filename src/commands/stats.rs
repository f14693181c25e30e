//! `manidext stats`: the dataset statistics report, made of SQL queries.

use super::sql::{SqlFormat, open_data};
use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args)]
pub(crate) struct StatsArgs {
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

pub(crate) fn run(args: StatsArgs) -> Result<ExitCode> {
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
