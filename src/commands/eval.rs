//! `manidext eval`: the paper's metrics of a generated folder beside the data's own.

use anyhow::Result;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args)]
pub(crate) struct EvalArgs {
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
pub(crate) enum EvalFormat {
    Table,
    Json,
}

pub(crate) fn run(args: EvalArgs) -> Result<ExitCode> {
    use train::eval::summary::{mode_summary, stage1_summary, stage1_table};
    use train::eval::{
        EvalOptions, category_table, contact_prior, evaluate, summarise, summarise_categories, table, write_scores,
    };
    // a generated folder in a bucket: read from a local copy; eval.parquet goes back
    let output = super::Output::open(&args.generated, false, &[])?;
    let generated = output.local.clone();
    let manifest = train::sample::generated::GeneratedManifest::read(&generated)?;
    let data_dir = super::location(&args.data.clone().unwrap_or_else(|| manifest.data.dir.clone()))?;
    let data = train::data::PrepData::open(&data_dir)?;
    let device = train::learn::device::open("flex").map_err(anyhow::Error::msg)?;
    let options = EvalOptions { hand_model: args.hand_model.clone(), ..EvalOptions::default() };
    let started = Instant::now();
    let (manifest, rows) = evaluate(&generated, &data, &device, &options, &mut |k, n, id| {
        if k < n {
            eprintln!("eval: [{}/{n}] {id}", k + 1);
        }
    })?;
    let path = generated.join("eval.parquet");
    write_scores(&path, &rows)?;
    output.sync()?;
    let summary = summarise(&rows);
    let categories = summarise_categories(&rows, &options.physics_datasets);
    let stage1 = stage1_summary(&rows);
    // the train split's modes per object (evaluate scored with the same)
    let modes = mode_summary(&rows, &contact_prior(&data)?.1);
    match args.format {
        EvalFormat::Table => {
            out!("{}", table(&summary, manifest.gt_contact));
            out!("{}", category_table(&categories));
            out!("{}", stage1_table(&stage1, &modes));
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
            let per_category: Vec<serde_json::Value> = categories
                .iter()
                .map(|(dataset, category, method, count, s)| {
                    serde_json::json!({
                        "dataset": dataset, "category": category, "method": method, "rows": count,
                        "pen_percent": s.penetration_rate().map(|r| 100.0 * r),
                        "mov": s.contact_movement().map(|v| v.0), "mov_std": s.contact_movement().map(|v| v.1),
                        "art": s.articulation_consistency().map(|v| v.0),
                        "art_std": s.articulation_consistency().map(|v| v.1),
                    })
                })
                .collect();
            let stage1_json: Vec<serde_json::Value> = stage1
                .iter()
                .map(|s| {
                    let rows: serde_json::Map<String, serde_json::Value> = s
                        .rows
                        .iter()
                        .map(|(label, v)| {
                            (
                                label.clone(),
                                serde_json::json!({
                                    "auc": v[0], "auc_candidates": v[1], "iou": v[2], "iou_candidates": v[3]
                                }),
                            )
                        })
                        .collect();
                    serde_json::json!({
                        "dataset": s.dataset, "sequences": s.sequences, "samples": s.samples,
                        "predictors": rows, "mode_accuracy": s.mode_accuracy,
                    })
                })
                .collect();
            let modes_json: Vec<serde_json::Value> = modes
                .iter()
                .map(|m| {
                    serde_json::json!({
                        "dataset": m.dataset, "object": m.object, "train": m.train, "test": m.test,
                        "sampled": m.sampled, "coverage": m.coverage,
                    })
                })
                .collect();
            outln!(
                "{}",
                serde_json::to_string_pretty(&serde_json::json!({
                    "summary": json, "categories": per_category, "gt_contact": manifest.gt_contact,
                    "stage1": stage1_json, "modes": modes_json,
                }))?
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
