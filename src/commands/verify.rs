//! `manidext verify`: a prep output checked against its raw inputs
//! (`pipeline::prep::job::verify`), and the ground truth's own metrics
//! (`train::eval::evaluate_truth`): what real captures score before any model.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub(crate) struct VerifyArgs {
    /// The prep output.
    #[arg(long, default_value = "out/sample")]
    data: PathBuf,
    /// Only these sequences (repeatable; default: all of them).
    #[arg(long = "sequence")]
    sequences: Vec<String>,
    /// Only every k-th of the output's sequences in id order, k chosen so that about N are
    /// checked (a quick look at a large output).
    #[arg(long)]
    limit: Option<usize>,
    /// Replace the root of the output's dataset (with --dataset when it has several): the
    /// raw files where they are now.
    #[arg(long)]
    input: Option<PathBuf>,
    /// The dataset --input replaces.
    #[arg(long)]
    dataset: Option<String>,
    /// The MANO folder (default: the one the manifest names); it must be the model the
    /// output was made with (its content hash is compared).
    #[arg(long)]
    hand_model: Option<PathBuf>,
    /// Metres: the largest vertex distance between stored and raw hands that passes.
    #[arg(long, default_value_t = 1e-6)]
    tolerance: f64,
    #[arg(long, value_enum, default_value_t = super::eval::EvalFormat::Table)]
    format: super::eval::EvalFormat,
    /// Also write the JSON report to this file (whatever --format prints).
    #[arg(long)]
    json: Option<PathBuf>,
}

pub(crate) fn run(args: VerifyArgs) -> Result<ExitCode> {
    use pipeline::prep::job::verify::{sequence_ids, verify};
    let data_dir = args.data.clone();
    let manifest_path = data_dir.join("manifest.json");
    let manifest: serde_json::Value = serde_json::from_slice(
        &std::fs::read(&manifest_path).map_err(|e| anyhow::anyhow!("{}: {e}", manifest_path.display()))?,
    )?;
    let mut config: pipeline::prep::config::PrepConfig = serde_json::from_value(manifest["config"].clone())
        .map_err(|e| anyhow::anyhow!("{}: config: {e}", manifest_path.display()))?;
    if let Some(input) = &args.input {
        let d = match &args.dataset {
            Some(name) => config.datasets.iter_mut().find(|d| &d.name == name),
            None if config.datasets.len() == 1 => config.datasets.first_mut(),
            None => anyhow::bail!("--input needs --dataset: {} has several datasets", data_dir.display()),
        };
        let d = d.ok_or_else(|| anyhow::anyhow!("{} has no dataset {:?}", data_dir.display(), args.dataset))?;
        d.root = input.clone();
    }
    if let Some(h) = &args.hand_model {
        config.hand_model = h.clone();
    }
    let all = sequence_ids(&data_dir)?;
    let ids: Vec<String> = if !args.sequences.is_empty() {
        args.sequences.clone()
    } else if let Some(n) = args.limit {
        let step = all.len().div_ceil(n.max(1)).max(1);
        all.iter().step_by(step).cloned().collect()
    } else {
        all
    };
    anyhow::ensure!(!ids.is_empty(), "{} holds no sequence to verify", data_dir.display());
    let checks = verify(&data_dir, &config, &ids, &mut |k, n, id| {
        if k < n {
            eprintln!("verify: [{}/{n}] {id}: raw against stored hands", k + 1);
        }
    })?;
    // the ground truth's metrics on the same sequences
    let data = train::data::PrepData::open(&data_dir)?;
    let indices: Vec<usize> = ids.iter().filter_map(|id| data.sequences.iter().position(|s| &s.id == id)).collect();
    let device = train::learn::device::open("flex").map_err(anyhow::Error::msg)?;
    let options = train::eval::EvalOptions { hand_model: args.hand_model.clone(), ..Default::default() };
    let rows = train::eval::evaluate_truth(&data, &indices, &device, &options, &mut |k, n, id| {
        if k < n {
            eprintln!("verify: [{}/{n}] {id}: the ground truth's metrics", k + 1);
        }
    })?;
    let summary = train::eval::summarise(&rows);
    let worst = checks.iter().map(|c| c.worst).fold(0.0, f64::max);
    let compared: usize = checks.iter().map(|c| c.hands).sum();
    // nothing compared is no pass
    let passed = worst <= args.tolerance && compared > 0;
    let frame = config.frame.name();
    let json = serde_json::json!({
        "frame": frame,
        "tolerance_m": args.tolerance,
        "largest_m": worst,
        "passed": passed,
        "sequences": checks.iter().map(|c| serde_json::json!({
            "id": c.id, "frames": c.frames, "hand_frames": c.hands, "largest_m": c.worst,
            "at": {"frame": c.worst_at.0, "hand": c.worst_at.1, "vertex": c.worst_at.2},
        })).collect::<Vec<_>>(),
        "ground_truth": summary.iter().map(|(dataset, _, count, s)| serde_json::json!({
            "dataset": dataset, "sequences": count, "frames": s.frames, "pen_cm3": s.pen(),
            "v_contact": s.v_contact(), "penetration_rate": s.penetration_rate(),
        })).collect::<Vec<_>>(),
    });
    if let Some(path) = &args.json {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&json)? + "\n")?;
        std::fs::rename(&tmp, path)?;
    }
    match args.format {
        super::eval::EvalFormat::Table => {
            outln!(
                "stored hands posed from {} against the raw hands the reader poses ({frame} frame)",
                data_dir.display()
            );
            outln!(
                "{:<44} {:>7} {:>12} {:>12}  {}",
                "sequence",
                "frames",
                "hand-frames",
                "largest (m)",
                "at (frame, hand, vertex)"
            );
            for c in &checks {
                let (f, h, v) = c.worst_at;
                outln!(
                    "{:<44} {:>7} {:>12} {:>12.3e}  ({f}, {}, {v})",
                    c.id,
                    c.frames,
                    c.hands,
                    c.worst,
                    ["left", "right"][h]
                );
            }
            outln!(
                "verify: the largest distance over {} sequences ({compared} hand-frames) is {worst:.3e} m: {} \
                 (tolerance {:.0e} m)",
                checks.len(),
                if passed { "passed" } else { "FAILED" },
                args.tolerance
            );
            outln!();
            outln!("the ground truth (the data's own hands), as eval scores it");
            outln!(
                "{:<10} {:>9} {:>8} {:>10} {:>11} {:>10}",
                "dataset",
                "sequences",
                "frames",
                "Pen cm3",
                "V-Contact",
                "PenRate"
            );
            for (dataset, _, count, s) in &summary {
                let f = |v: Option<f64>, d: usize| v.map_or("-".to_owned(), |v| format!("{v:.d$}"));
                outln!(
                    "{:<10} {:>9} {:>8} {:>10} {:>11} {:>10}",
                    dataset,
                    count,
                    s.frames,
                    f(s.pen(), 3),
                    f(s.v_contact(), 3),
                    f(s.penetration_rate(), 4)
                );
            }
        }
        super::eval::EvalFormat::Json => {
            outln!("{}", serde_json::to_string_pretty(&json)?);
        }
    }
    Ok(if passed { ExitCode::SUCCESS } else { ExitCode::from(4) })
}
