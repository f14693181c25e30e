//! Running a prep: [`run`] takes the phases in order, and the loop reads (one thread),
//! computes (rayon) and writes (in sequence order) the sequences the journal lacks.

use super::embedding::embedding_for;
use super::outputs::{write_manifest, write_tables};
use super::plan::{Plan, Work, plan};
use super::resume::{remove_stale_shards, resume_journal};
use super::{InputFile, JOURNAL, Journal, MANIFEST, NO_CONTACT, Progress, RunOptions, Skipped, Summary};
use crate::datasets::{RawSequence, SequenceInfo};
use crate::embed::{self, Embedding};
use crate::formats::{Error, Result};
use crate::prep::config::PrepConfig;
use crate::prep::process::{Context, Kept, Outcome, StageParams, process};
use crate::prep::sink::{Location, Sink, io};
use crate::prep::tables::SequenceRecord;
use crate::stages::labels;
use crate::store::{self, write_atomic};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::Instant;

fn relative(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// What the writer needs of a loaded sequence besides the stage outcome.
struct Loaded {
    info: SequenceInfo,
    fps: f64,
    source_frame_count: u32,
    shape_source: String,
    present: [bool; 2],
    hand_template_files: [Option<String>; 2],
    articulation_residual: Option<f64>,
    pivot_residual: Option<f64>,
    inputs: Vec<InputFile>,
}

impl Loaded {
    fn of(raw: &RawSequence, inputs: Vec<InputFile>) -> Loaded {
        Loaded {
            info: raw.info.clone(),
            fps: raw.fps,
            source_frame_count: raw.source_frame_count,
            shape_source: raw.shape_source.clone(),
            present: raw.present(),
            hand_template_files: raw
                .models
                .each_ref()
                .map(|m| m.as_ref().and_then(|m| m.source.as_deref()).map(relative)),
            articulation_residual: raw.articulation_residual,
            pivot_residual: raw.pivot_residual,
            inputs,
        }
    }
}

impl SequenceRecord {
    fn new(work: &SequenceInfo, meta: Loaded, kept: &Kept, location: Location) -> SequenceRecord {
        let r = kept.start.rotation;
        SequenceRecord {
            id: work.id.clone(),
            dataset: work.dataset.clone(),
            subject: meta.info.subject.clone(),
            object: meta.info.object.clone(),
            action: meta.info.action.clone(),
            split: work.split.clone(),
            fps: meta.fps,
            source_fps: meta.info.source_fps,
            raw_frames: meta.source_frame_count,
            clip_start: kept.source_clip.start,
            clip_end: kept.source_clip.end,
            frames: kept.batch.num_rows() as u32,
            betas: kept.betas.iter().flatten().copied().collect(),
            source_betas: kept.source_betas.map(|b| b.iter().flatten().copied().collect()),
            hand_template_files: meta.hand_template_files,
            start_rotation: (0..3).flat_map(|i| (0..3).map(move |j| r[(i, j)])).collect(),
            start_translation: kept.start.translation.iter().copied().collect(),
            start_articulation: kept.start.articulation,
            source_files: meta.info.source_files.iter().map(|p| relative(p)).collect(),
            shape_source: meta.shape_source,
            hands_present: meta.present,
            contact_agreement: kept.contact_agreement,
            articulation_residual: meta.articulation_residual,
            pivot_residual: meta.pivot_residual,
            location,
        }
    }
}

/// Runs prep. Returns the summary; the error of the first bad sequence unless
/// `keep_going` (then bad sequences are in `summary.skipped`).
pub fn run(config: &PrepConfig, options: &RunOptions, progress: &mut dyn FnMut(Progress<'_>)) -> Result<Summary> {
    let started = Instant::now();
    let plan = plan(config, options)?;
    let out = config.out.clone();
    if !store::is_remote(&out) {
        std::fs::create_dir_all(&out).map_err(io(&out))?;
    }
    let embedding = embedding_for(config, &plan.hands, &out, &mut |m| progress(Progress::Note(m)))?;
    // the shards are about to change: a reader must not pair an earlier run's manifest
    // with this run's shards (the manifest comes back last, when everything is in place)
    store::remove(&out.join(MANIFEST))?;
    let staging = store::Staging::for_output(&out)?;
    let mut journal = resume_journal(&plan, &out, options, &mut |m| progress(Progress::Note(m)))?;
    let mut summary = process_sequences(config, options, &plan, &embedding, &mut journal, &staging.dir, progress)?;
    // shards of an earlier run that this one did not write (another dataset selection,
    // fewer sequences) would otherwise be read as part of the output
    let written: BTreeSet<&str> = journal.shards.iter().map(|s| s.path.as_str()).collect();
    remove_stale_shards(&out, &written)?;
    let tables = write_tables(config, &plan, &journal, &out)?;
    for s in &journal.sequences {
        if let Some([a, n]) = s.contact_agreement {
            let e = summary.contact_agreement.entry(s.dataset.clone()).or_insert([0, 0]);
            e[0] += u64::from(a);
            e[1] += u64::from(n);
        }
    }
    summary.notes = tables.notes.clone();
    let manifest = write_manifest(config, options, &plan, &embedding, &journal, tables, &out)?;
    summary.bytes = manifest.shards.iter().map(|s| s.bytes).sum();
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

/// Reads (one thread), computes (rayon) and writes (in sequence order) every sequence
/// the journal does not hold yet, with at most `jobs + 1` sequences in memory; the
/// journal is rewritten after every closed shard.
fn process_sequences(
    config: &PrepConfig,
    options: &RunOptions,
    plan: &Plan,
    embedding: &Embedding,
    journal: &mut Journal,
    staging: &Path,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<Summary> {
    let out = &config.out;
    let journal_path = out.join(JOURNAL);
    let distances = labels::embedding_distances(&embedding.values, embedding.vertices, embedding.dim);
    let params = StageParams {
        contact_threshold: config.contact_threshold,
        clip_margin: config.clip_margin,
        contact_sigma: config.contact_sigma,
        frame: config.frame,
    };
    let resumed_shards = journal.shards.len();
    let done: BTreeSet<String> =
        journal.sequences.iter().map(|s| s.id.clone()).chain(journal.skipped.iter().map(|s| s.id.clone())).collect();
    let mut next_index: BTreeMap<(String, String), u32> = BTreeMap::new();
    for shard in &journal.shards {
        if let Some(seq) = journal.sequences.iter().find(|s| s.location.shard == shard.path) {
            *next_index.entry((seq.dataset.clone(), seq.split.clone())).or_insert(0) += 1;
        }
    }
    let todo: Vec<&Work> = plan.work.iter().filter(|w| !done.contains(&w.info.id)).collect();
    let mut summary = Summary { sequences_total: plan.work.len(), resumed_shards, ..Summary::default() };
    summary.kept = journal.sequences.len();
    summary.frames_out = journal.sequences.iter().map(|s| u64::from(s.frames)).sum();
    summary.skipped = journal.skipped.clone();
    progress(Progress::Start { sequences: todo.len(), frames: 0 });

    let metadata = vec![
        (schemas::tables::keys::SCHEMA_VERSION.to_owned(), schemas::SCHEMA_VERSION.to_owned()),
        (schemas::tables::keys::CONFIG_HASH.to_owned(), plan.output_hash.clone()),
        (schemas::tables::keys::HAND_MODEL_HASH.to_owned(), plan.hand_model_hash.clone()),
        (schemas::tables::keys::EMBEDDING_HASH.to_owned(), embed::embedding_hash(embedding)),
        (
            schemas::tables::keys::BPS_HASH.to_owned(),
            serde_json::to_string(&plan.bps_hashes).expect("hashes serialise"),
        ),
    ];
    let target = (config.shard_target_mb * 1024.0 * 1024.0) as u64;
    let row_group = ((config.row_group_mb * 1024.0 * 1024.0) as usize).max(1);
    let mut sink = Sink::new(out, staging, target.max(1), row_group, metadata, next_index);
    let threads =
        if config.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { config.jobs };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::malformed("threads", e.to_string()))?;
    let in_flight = threads + 1;

    let result = std::thread::scope(|scope| -> Result<()> {
        // tickets bound the sequences in memory; the writer returns one per sequence written
        let (ticket_tx, ticket_rx) = sync_channel::<()>(in_flight);
        for _ in 0..in_flight {
            ticket_tx.send(()).expect("fresh channel");
        }
        let (raw_tx, raw_rx) = sync_channel::<(usize, Result<(RawSequence, Vec<InputFile>)>)>(in_flight);
        let (out_tx, out_rx) = sync_channel::<(usize, Result<Outcome>, u64, Option<Loaded>)>(in_flight);
        let sources = &plan.sources;
        let hands = &plan.hands;
        let todo_ref = &todo;
        scope.spawn(move || {
            for (slot, w) in todo_ref.iter().enumerate() {
                if ticket_rx.recv().is_err() {
                    return;
                }
                // inputs are hashed here, off the serial writer
                let raw = sources[w.dataset].load(w.index, hands).and_then(|raw| {
                    let inputs = input_files(&raw.info.source_files)?;
                    Ok((raw, inputs))
                });
                if raw_tx.send((slot, raw)).is_err() {
                    return;
                }
            }
        });
        let bases = &plan.bases;
        let distances = &distances;
        let params = &params;
        let worker = scope.spawn(move || {
            pool.install(|| {
                use rayon::iter::{ParallelBridge, ParallelIterator};
                raw_rx.into_iter().par_bridge().for_each(|(slot, loaded)| {
                    let (outcome, frames, meta) = match loaded {
                        Ok((raw, inputs)) => {
                            let frames = raw.frames() as u64;
                            let ctx = Context {
                                hands,
                                basis: &bases[todo_ref[slot].dataset],
                                embedding_distance: distances,
                                params,
                            };
                            (process_caught(&raw, &ctx), frames, Some(Loaded::of(&raw, inputs)))
                        }
                        Err(e) => (Err(e), 0, None),
                    };
                    let _ = out_tx.send((slot, outcome, frames, meta));
                });
            });
        });
        // the writer: strictly in order
        let mut pending: HashMap<usize, (Result<Outcome>, u64, Option<Loaded>)> = HashMap::new();
        let mut next = 0usize;
        let mut failure = None;
        while next < todo.len() {
            let Ok((slot, outcome, frames, meta)) = out_rx.recv() else { break };
            pending.insert(slot, (outcome, frames, meta));
            while let Some((outcome, frames, meta)) = pending.remove(&next) {
                let w = todo[next];
                next += 1;
                let _ = ticket_tx.send(());
                summary.frames_in += frames;
                match outcome {
                    Ok(Outcome::NoContact) => {
                        let s = Skipped { id: w.info.id.clone(), reason: NO_CONTACT.into() };
                        summary.skipped.push(s.clone());
                        journal.skipped.push(s);
                        progress(Progress::Sequence { id: &w.info.id, frames, kept: false });
                    }
                    Ok(Outcome::Kept(kept)) => {
                        let meta = meta.expect("a kept sequence was loaded");
                        let (location, closed) = sink.write(&w.info.dataset, &w.info.split, &w.info.id, &kept.batch)?;
                        summary.kept += 1;
                        summary.frames_out += kept.batch.num_rows() as u64;
                        if kept.clip.len() < frames as usize {
                            summary.clipped += 1;
                        }
                        journal.inputs.extend(meta.inputs.iter().cloned());
                        journal.sequences.push(SequenceRecord::new(&w.info, meta, &kept, location));
                        if let Some(shard) = closed {
                            journal.shards.push(shard);
                            write_atomic(
                                &journal_path,
                                &serde_json::to_vec_pretty(&*journal).expect("journal serialises"),
                            )?;
                        }
                        progress(Progress::Sequence { id: &w.info.id, frames, kept: true });
                    }
                    Err(e) => {
                        if options.keep_going {
                            let s = Skipped { id: w.info.id.clone(), reason: e.to_string() };
                            summary.skipped.push(s.clone());
                            journal.skipped.push(s);
                            progress(Progress::Sequence { id: &w.info.id, frames, kept: false });
                        } else {
                            failure = Some(e);
                            break;
                        }
                    }
                }
            }
            if failure.is_some() {
                break;
            }
        }
        drop(ticket_tx);
        drop(out_rx);
        let _ = worker.join();
        match failure {
            Some(e) => Err(e),
            None if next < todo.len() => {
                Err(Error::malformed("prep", format!("the workers stopped after {next} of {} sequences", todo.len())))
            }
            None => Ok(()),
        }
    });
    if let Err(e) = result {
        sink.abandon();
        return Err(e);
    }
    for shard in sink.finish()? {
        journal.shards.push(shard);
    }
    write_atomic(&journal_path, &serde_json::to_vec_pretty(&*journal).expect("journal serialises"))?;
    Ok(summary)
}

/// [`process`], with a panic (a bug) turned into this sequence's error instead of taking
/// the run down.
fn process_caught(raw: &RawSequence, ctx: &Context<'_>) -> Result<Outcome> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| process(raw, ctx))).unwrap_or_else(|panic| {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(Error::malformed("prep", format!("internal error while processing: {message}")))
    })
}

/// Size and SHA-256 of each source file, for the manifest.
fn input_files(files: &[PathBuf]) -> Result<Vec<InputFile>> {
    files
        .iter()
        .map(|f| {
            Ok(InputFile {
                path: relative(f),
                bytes: std::fs::metadata(f).map_err(io(f))?.len(),
                sha256: store::sha256(f)?,
            })
        })
        .collect()
}
