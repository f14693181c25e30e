//! What a run writes after its sequences: the side tables and, last, the manifest.

use super::plan::Plan;
use super::{Journal, MANIFEST, Manifest, RunOptions};
use crate::embed::{self, Embedding};
use crate::formats::{Error, Result};
use crate::prep::config::PrepConfig;
use crate::prep::tables::{self, template_id};
use crate::stages::object::ObjectModel;
use crate::store::write_atomic;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// What the side tables produced that the manifest records.
pub(super) struct Tables {
    pub(super) notes: Vec<String>,
    /// Template id → sha256 of its vertices.
    hand_templates: BTreeMap<String, String>,
}

/// `sequences.parquet`, `objects.parquet`, `hand_templates.parquet` and
/// `bps_basis.parquet` for the whole output (resumed sequences included), and the
/// findings worth a user's attention.
pub(super) fn write_tables(config: &PrepConfig, plan: &Plan, journal: &Journal, out: &Path) -> Result<Tables> {
    let mut sequences = journal.sequences.clone();
    sequences.sort_by(|a, b| a.id.cmp(&b.id));
    let mut objects: BTreeMap<(String, String), Arc<ObjectModel>> = BTreeMap::new();
    let mut templates: BTreeMap<String, tables::HandTemplate> = BTreeMap::new();
    for (source, dataset) in plan.sources.iter().zip(&config.datasets) {
        for s in sequences.iter().filter(|s| s.dataset == dataset.name) {
            let key = (dataset.name.clone(), s.object.clone());
            if let std::collections::btree_map::Entry::Vacant(slot) = objects.entry(key) {
                slot.insert(source.object(&s.object)?);
            }
            for (side, file) in ["left", "right"].iter().zip(&s.hand_template_files) {
                let (Some(file), Some(id)) = (file, template_id(s, side)) else { continue };
                // a subject's sequences share their template file: read it once
                if templates.get(&id).is_some_and(|known| known.source == *file) {
                    continue;
                }
                let template = tables::HandTemplate::load(&s.dataset, &s.subject, side, Path::new(file))?;
                match templates.get(&id) {
                    Some(known) if known.sha256 != template.sha256 => {
                        return Err(Error::malformed(
                            "prep",
                            format!("two personalised templates for {id}: {} and {file}", known.source),
                        ));
                    }
                    Some(_) => {}
                    None => {
                        templates.insert(id, template);
                    }
                }
            }
        }
    }
    let mut notes = Vec::new();
    for s in &sequences {
        let Some(dataset) = config.dataset(&s.dataset) else { continue };
        let tolerance = dataset.articulation_tolerance.unwrap_or(1e-3);
        if let (Some(r), Some(t)) = (s.articulation_residual, s.pivot_residual)
            && (r > tolerance || t > tolerance)
        {
            notes.push(format!(
                "{}: the moving part does not turn about one fixed axis (residual {r:.2e} rad, {:.2} mm); its \
                 articulation angle is the best single-hinge fit",
                s.id,
                t * 1000.0
            ));
        }
        if s.shape_source.contains(crate::datasets::grab::MEAN_SHAPE) {
            notes.push(format!(
                "{}: no personalised hand template; posed with MANO's mean shape (allow_mean_shape) [{}]",
                s.id, s.shape_source
            ));
        }
    }
    tables::write_sequences(&out.join("sequences.parquet"), &sequences)?;
    tables::write_objects(&out.join("objects.parquet"), &objects)?;
    tables::write_hand_templates(&out.join("hand_templates.parquet"), &templates)?;
    tables::write_bps(
        &out.join("bps_basis.parquet"),
        &config.datasets.iter().map(|d| d.name.clone()).zip(plan.bases.iter().cloned()).collect::<Vec<_>>(),
    )?;
    let hand_templates = templates.into_iter().map(|(id, t)| (id, t.sha256)).collect();
    Ok(Tables { notes, hand_templates })
}

/// `manifest.json`, last, atomically.
pub(super) fn write_manifest(
    config: &PrepConfig,
    options: &RunOptions,
    plan: &Plan,
    embedding: &Embedding,
    journal: &Journal,
    tables: Tables,
    out: &Path,
) -> Result<Manifest> {
    let mut shards = journal.shards.clone();
    shards.sort_by(|a, b| a.path.cmp(&b.path));
    let mut inputs = journal.inputs.clone();
    inputs.sort_by(|a, b| a.path.cmp(&b.path));
    inputs.dedup();
    let mut skipped = journal.skipped.clone();
    skipped.sort_by(|a, b| a.id.cmp(&b.id));
    let manifest = Manifest {
        schema_version: schemas::SCHEMA_VERSION.into(),
        config: config.clone(),
        config_hash: plan.output_hash.clone(),
        embedding_hash: embed::embedding_hash(embedding),
        hand_model_hash: plan.hand_model_hash.clone(),
        hand_templates: tables.hand_templates,
        bps_basis: plan.bps_hashes.clone(),
        shard_of: options.shard.map(|(i, n)| format!("{i}/{n}")),
        sequences: journal.sequences.len(),
        frames: journal.sequences.iter().map(|s| u64::from(s.frames)).sum(),
        inputs,
        shards,
        skipped,
        notes: tables.notes,
        planned: Some(plan.planned.clone()),
        merged_from: Vec::new(),
    };
    write_atomic(&out.join(MANIFEST), &serde_json::to_vec_pretty(&manifest).expect("manifest serialises"))?;
    Ok(manifest)
}
