//! The prep job: discover → read (one thread) → compute (rayon) → write (in sequence
//! order), with at most `in_flight` sequences in memory, a journal after every finished
//! shard (for `--resume`), the side tables and finally the manifest.

use super::config::DatasetConfig;
use super::config::PrepConfig;
use super::process::{Context, Kept, Outcome, StageParams, process};
use super::sink::{Location, ShardRecord, Sink, io};
use super::tables::{SequenceRecord, template_id};
use crate::datasets::{RawSequence, SequenceInfo, arctic, grab, hoi4d};
use crate::embed::{self, Embedding};
use crate::formats::{Error, Result};
use crate::geometry::geodesic::Surface;
use crate::hand::{HandModels, LoadOptions};
use crate::stages::bps::Basis;
use crate::stages::labels;
use crate::stages::object::ObjectModel;
use crate::store::{self, write_atomic};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::sync_channel;
use std::time::Instant;

/// Options that are not part of the config (they do not change the output).
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub resume: bool,
    pub keep_going: bool,
    /// `(i, n)`: only sequences whose id hashes to i modulo n.
    pub shard: Option<(u64, u64)>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub id: String,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputFile {
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

/// What `--resume` needs: finished shards with their sequences.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Journal {
    /// `PrepConfig::output_hash` of the run.
    config_hash: String,
    #[serde(default)]
    hand_model_hash: String,
    shards: Vec<ShardRecord>,
    sequences: Vec<SequenceRecord>,
    skipped: Vec<Skipped>,
    inputs: Vec<InputFile>,
}

const JOURNAL: &str = ".prep-journal.json";
const NO_CONTACT: &str = "no frame in contact";
pub const MANIFEST: &str = "manifest.json";

/// `manifest.json`, written last.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest {
    pub schema_version: String,
    pub config: PrepConfig,
    /// Settings and hand model together: what a resume and a trainer compare.
    pub config_hash: String,
    pub embedding_hash: String,
    /// `HandModels::content_hash` of both hands (the left-hand fix applied when asked).
    pub hand_model_hash: String,
    /// `hand_templates.parquet`: template id → sha256 of its f32 vertices (absent in
    /// outputs before schema 0.3.0, which a reader then refuses by their version).
    #[serde(default)]
    pub hand_templates: BTreeMap<String, String>,
    pub bps_basis: BTreeMap<String, String>,
    pub shard_of: Option<String>,
    pub sequences: usize,
    pub frames: u64,
    pub inputs: Vec<InputFile>,
    pub shards: Vec<ShardRecord>,
    pub skipped: Vec<Skipped>,
    /// Findings worth a user's attention (articulation that is not one hinge, ...).
    pub notes: Vec<String>,
    /// Every sequence the sources list (before `--shard`): a merge checks its parts
    /// against it. None in outputs made before the key existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned: Option<Planned>,
    /// For the output of `manidext merge`: the parts it was merged from.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub merged_from: Vec<MergedPart>,
}

/// The sequences a prep's sources list, whatever `--shard` selects of them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Planned {
    pub sequences: usize,
    /// SHA-256 of the sorted ids, each followed by a newline.
    pub ids_sha256: String,
}

impl Planned {
    pub fn of<'a>(ids: impl Iterator<Item = &'a str>) -> Planned {
        let mut ids: Vec<&str> = ids.collect();
        ids.sort_unstable();
        let mut h = Sha256::new();
        for id in &ids {
            h.update(id.as_bytes());
            h.update(b"\n");
        }
        Planned { sequences: ids.len(), ids_sha256: crate::embed::hex(&h.finalize()) }
    }
}

/// One part of a merged output, as its manifest records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergedPart {
    /// The part's folder or `s3://` prefix when it was merged.
    pub path: String,
    pub shard_of: String,
    /// sha256 of the part's `manifest.json`.
    pub manifest_sha256: String,
}

/// What happened, for the summary.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub sequences_total: usize,
    pub kept: usize,
    /// Kept sequences that lost frames to clipping.
    pub clipped: usize,
    pub skipped: Vec<Skipped>,
    pub frames_in: u64,
    pub frames_out: u64,
    pub bytes: u64,
    pub resumed_shards: usize,
    pub seconds: f64,
    /// Per dataset with contact labels: (frames agreeing, frames compared).
    pub contact_agreement: BTreeMap<String, [u64; 2]>,
    pub notes: Vec<String>,
}

/// Progress events for the CLI.
pub enum Progress<'a> {
    Start { sequences: usize, frames: u64 },
    Note(&'a str),
    Sequence { id: &'a str, frames: u64, kept: bool },
}

/// Stable hash of a sequence id (for `--shard`).
pub fn id_hash(id: &str) -> u64 {
    let d = Sha256::digest(id.as_bytes());
    u64::from_le_bytes(d[..8].try_into().expect("8 bytes"))
}

fn relative(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

fn embedding_for(config: &PrepConfig, hands: &HandModels, out: &Path, note: &mut dyn FnMut(&str)) -> Result<Embedding> {
    use embed::Correspondence;
    let template = &hands.right;
    let model_hash = embed::template_hash(&template.v_template, &template.faces);
    let cached = out.join("hand_embedding.parquet");
    let wanted = config.correspondence;
    if let Some(source) = &config.embedding {
        let stored = embed::read_parquet(source)?;
        let problem = if stored.template_hash != model_hash || stored.embedding.vertices != template.num_vertices() {
            Some("was made for another hand template".to_owned())
        } else if stored.correspondence != wanted {
            Some(format!("holds the {} representation, but the config asks for {wanted}", stored.correspondence))
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(Error::malformed("embedding", format!("{} {problem}", source.display())));
        }
        if source != &cached {
            write_embedding(&cached, &stored.embedding, wanted, &stored.config.unwrap_or_default(), &model_hash)?;
        }
        return Ok(stored.embedding);
    }
    let mut embedding = match wanted {
        // a table read off the template: cheap, made afresh every run
        Correspondence::Parts => embed::parts(&template.weights),
        Correspondence::Vertex => embed::vertex_coordinates(&template.v_template),
        Correspondence::Geodesic => {
            if store::is_file(&cached)? {
                let stored = embed::read_parquet(&cached)?;
                if stored.template_hash == model_hash
                    && stored.embedding.vertices == template.num_vertices()
                    && stored.correspondence == wanted
                    && stored.config.as_ref() == Some(&config.embedding_config)
                {
                    return Ok(stored.embedding);
                }
            }
            note("computing the hand embedding (geodesics + Adam); it is cached in the output for later runs");
            let surface = Surface::new(&template.v_template, &template.faces)
                .map_err(|e| Error::malformed("geodesic", e.to_string()))?;
            let geodesic = surface.all_pairs().map_err(|e| Error::malformed("geodesic", e.to_string()))?;
            embed::optimise(&geodesic, template.num_vertices(), &config.embedding_config, 1000, |_, _| {})
                .map_err(|e| Error::malformed("embedding", e.to_string()))?
        }
    };
    write_embedding(&cached, &embedding, wanted, &config.embedding_config, &model_hash)?;
    // use exactly what is stored (f32), so that a run reading the cache gives the same bits
    for v in &mut embedding.values {
        *v = f64::from(*v as f32);
    }
    Ok(embedding)
}

fn write_embedding(
    path: &Path,
    e: &Embedding,
    correspondence: embed::Correspondence,
    c: &embed::EmbedConfig,
    hash: &str,
) -> Result<()> {
    embed::write_parquet(path, e, correspondence, c, hash).map(|_| ())
}

/// One configured dataset.
enum Source {
    Arctic(arctic::Arctic, Vec<arctic::SequenceRef>, Vec<SequenceInfo>, Option<f64>),
    Grab(grab::Grab),
    Hoi4d(hoi4d::Hoi4d),
}

impl Source {
    fn open(d: &DatasetConfig) -> Result<Source> {
        let config_error = |m: String| Error::malformed("config", format!("dataset {:?}: {m}", d.name));
        match &d.categories {
            Some(_) if d.name != "hoi4d" => {
                return Err(config_error("categories is a HOI4D setting (its <category>_meta.torch files)".into()));
            }
            Some(c) if c.is_empty() => return Err(config_error("categories is empty: name at least one".into())),
            _ => {}
        }
        Ok(match d.name.as_str() {
            "arctic" => {
                let a = arctic::Arctic::new(&d.root, &d.test_subjects)?;
                let refs = a.discover()?;
                let infos = refs.iter().map(|r| r.info.clone()).collect();
                Source::Arctic(a, refs, infos, d.fps)
            }
            "grab" => {
                let split = match d.split.as_deref().unwrap_or("subject") {
                    "subject" => grab::Split::Subjects(d.test_subjects.clone()),
                    "object" => {
                        let own = |l: &[&str]| l.iter().map(|s| s.to_string()).collect::<Vec<_>>();
                        grab::Split::Objects {
                            test: d.test_objects.clone().unwrap_or_else(|| own(grab::OBJECT_SPLIT_TEST)),
                            val: d.val_objects.clone().unwrap_or_else(|| own(grab::OBJECT_SPLIT_VAL)),
                        }
                    }
                    other => return Err(config_error(format!("split {other:?}: expected \"subject\" or \"object\""))),
                };
                let options = grab::GrabOptions {
                    split,
                    fps: d.fps.unwrap_or(30.0),
                    pose_tolerance: d.pose_tolerance.unwrap_or(1e-4),
                    allow_mean_shape: d.allow_mean_shape,
                };
                Source::Grab(grab::Grab::open(&d.root, options)?)
            }
            "hoi4d" => {
                let use_lists = match d.split.as_deref().unwrap_or("lists") {
                    "lists" => true,
                    "instance" => false,
                    other => return Err(config_error(format!("split {other:?}: expected \"lists\" or \"instance\""))),
                };
                let default_tests = || {
                    hoi4d::TEST_INSTANCES
                        .iter()
                        .flat_map(|(c, ns)| ns.iter().map(move |n| format!("{c}/{n}")))
                        .collect::<Vec<_>>()
                };
                let options = hoi4d::Hoi4dOptions {
                    use_lists,
                    test_instances: d.test_instances.clone().unwrap_or_else(default_tests),
                    source_fps: d.source_fps.unwrap_or(hoi4d::SOURCE_FPS),
                    fps: d.fps,
                    articulation_tolerance: d.articulation_tolerance.unwrap_or(1e-3),
                    categories: d.categories.clone(),
                };
                Source::Hoi4d(hoi4d::Hoi4d::open(&d.root, options)?)
            }
            other => {
                return Err(Error::malformed(
                    "config",
                    format!("dataset {other:?} is not known (arctic, grab and hoi4d are)"),
                ));
            }
        })
    }

    fn sequences(&self) -> &[SequenceInfo] {
        match self {
            Source::Arctic(_, _, infos, _) => infos,
            Source::Grab(g) => g.sequences(),
            Source::Hoi4d(h) => h.sequences(),
        }
    }

    /// Loads the `index`-th of [`sequences`](Self::sequences).
    fn load(&self, index: usize, hands: &HandModels) -> Result<RawSequence> {
        let info = &self.sequences()[index];
        match self {
            Source::Arctic(a, refs, _, fps) => {
                let raw = a.load(&refs[index], hands)?;
                match fps {
                    Some(f) => raw.resample(*f),
                    None => Ok(raw),
                }
            }
            Source::Grab(g) => g.load(info, hands),
            Source::Hoi4d(h) => h.load(info, hands),
        }
    }

    fn object(&self, name: &str) -> Result<Arc<ObjectModel>> {
        match self {
            Source::Arctic(a, ..) => a.object(name),
            Source::Grab(g) => g.object(name),
            Source::Hoi4d(h) => h.object(name),
        }
    }
}

struct Work {
    dataset: usize,
    /// Position in the source's sequence list.
    index: usize,
    info: SequenceInfo,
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

/// What a run will do, known before any expensive work: the hand models, every source
/// opened and listed (so a missing folder or a bad model fails at once), the sequences
/// to process and the hashes that identify the output.
struct Plan {
    hands: HandModels,
    sources: Vec<Source>,
    bases: Vec<Basis>,
    work: Vec<Work>,
    bps_hashes: BTreeMap<String, String>,
    hand_model_hash: String,
    /// Config settings and hand model together (`PrepConfig::output_hash`).
    output_hash: String,
    planned: Planned,
}

/// Loads the hand models, opens and lists every source, checks the ids are unique.
fn plan(config: &PrepConfig, options: &RunOptions) -> Result<Plan> {
    let load = LoadOptions { fix_left_shapedirs: config.left_shapedirs_fix, ..LoadOptions::default() };
    let hands = HandModels::load_dir(&config.hand_model, &load)?;
    let hand_model_hash = hands.content_hash();
    let mut sources = Vec::new();
    let mut bases = Vec::new();
    let mut work = Vec::new();
    let mut all_ids = Vec::new();
    for (d, dataset) in config.datasets.iter().enumerate() {
        if config.datasets[..d].iter().any(|o| o.name == dataset.name) {
            return Err(Error::malformed("config", format!("dataset {:?} is listed twice", dataset.name)));
        }
        let source = Source::open(dataset)?;
        for (index, s) in source.sequences().iter().enumerate() {
            all_ids.push(s.id.clone());
            if options.shard.is_none_or(|(i, n)| id_hash(&s.id) % n == i) {
                work.push(Work { dataset: d, index, info: s.clone() });
            }
        }
        bases.push(Basis::new(schemas::BPS_POINTS, dataset.bps_radius, config.bps_seed));
        sources.push(source);
    }
    let mut ids: Vec<&str> = work.iter().map(|w| w.info.id.as_str()).collect();
    ids.sort_unstable();
    if let Some(pair) = ids.windows(2).find(|p| p[0] == p[1]) {
        return Err(Error::malformed("prep", format!("two sequences have the id {}", pair[0])));
    }
    let bps_hashes = config.datasets.iter().zip(&bases).map(|(d, b)| (d.name.clone(), b.hash())).collect();
    let output_hash = config.output_hash(&hand_model_hash);
    let planned = Planned::of(all_ids.iter().map(String::as_str));
    Ok(Plan { hands, sources, bases, work, bps_hashes, hand_model_hash, output_hash, planned })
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

/// The journal this run starts from: with `--resume`, the interrupted run's verified
/// shards (each shard stream's verified prefix) and what they hold; otherwise empty.
/// Leftover `*.partial` files are removed either way.
fn resume_journal(plan: &Plan, out: &Path, options: &RunOptions, note: &mut dyn FnMut(&str)) -> Result<Journal> {
    let mut journal = Journal {
        config_hash: plan.output_hash.clone(),
        hand_model_hash: plan.hand_model_hash.clone(),
        ..Journal::default()
    };
    let journal_path = out.join(JOURNAL);
    let text = if options.resume { store::read_if_exists(&journal_path)? } else { None };
    if let Some(text) = text {
        let old: Journal = serde_json::from_slice(&text)
            .map_err(|e| Error::malformed("journal", e.to_string()).in_file(&journal_path))?;
        if old.hand_model_hash != plan.hand_model_hash {
            // another MANO (or the left-hand fix) poses every hand differently: nothing kept
            note("the hand model differs from the interrupted run's: every sequence is redone");
        } else if old.config_hash != plan.output_hash {
            return Err(Error::malformed(
                "resume",
                "the configuration changed since the interrupted run; start without --resume",
            )
            .in_file(&journal_path));
        } else {
            keep_verified(old, &mut journal, out)?;
        }
    }
    // leftovers of a crashed run are never taken for output (an object store has none:
    // its objects are put whole)
    if !store::is_remote(out) {
        remove_partials(&out.join("frames"))?;
        store::remove_temporaries(out)?;
    }
    Ok(journal)
}

/// Moves into `journal` the shards of `old` whose files still have their checksums.
/// Shards are numbered per (dataset, split): each stream keeps its verified prefix only,
/// so that the numbers of redone shards never collide with kept ones.
fn keep_verified(old: Journal, journal: &mut Journal, out: &Path) -> Result<()> {
    let mut broken: BTreeSet<String> = BTreeSet::new();
    for shard in old.shards {
        let stream = shard.path.rsplit_once('/').map_or(String::new(), |(dir, _)| dir.to_owned());
        let path = out.join(&shard.path);
        if !broken.contains(&stream) && store::is_file(&path)? && store::sha256(&path)? == shard.sha256 {
            journal.sequences.extend(old.sequences.iter().filter(|s| s.location.shard == shard.path).cloned());
            journal.shards.push(shard);
        } else {
            broken.insert(stream);
        }
    }
    // sequences without contact stay skipped; failed ones are tried again
    journal.skipped = old.skipped.into_iter().filter(|s| s.reason == NO_CONTACT).collect();
    journal.inputs =
        old.inputs.into_iter().filter(|i| journal.sequences.iter().any(|s| s.source_files.contains(&i.path))).collect();
    Ok(())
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

/// What the side tables produced that the manifest records.
struct Tables {
    notes: Vec<String>,
    /// Template id → sha256 of its vertices.
    hand_templates: BTreeMap<String, String>,
}

/// `sequences.parquet`, `objects.parquet`, `hand_templates.parquet` and
/// `bps_basis.parquet` for the whole output (resumed sequences included), and the
/// findings worth a user's attention.
fn write_tables(config: &PrepConfig, plan: &Plan, journal: &Journal, out: &Path) -> Result<Tables> {
    let mut sequences = journal.sequences.clone();
    sequences.sort_by(|a, b| a.id.cmp(&b.id));
    let mut objects: BTreeMap<(String, String), Arc<ObjectModel>> = BTreeMap::new();
    let mut templates: BTreeMap<String, super::tables::HandTemplate> = BTreeMap::new();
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
                let template = super::tables::HandTemplate::load(&s.dataset, &s.subject, side, Path::new(file))?;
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
    super::tables::write_sequences(&out.join("sequences.parquet"), &sequences)?;
    super::tables::write_objects(&out.join("objects.parquet"), &objects)?;
    super::tables::write_hand_templates(&out.join("hand_templates.parquet"), &templates)?;
    super::tables::write_bps(
        &out.join("bps_basis.parquet"),
        &config.datasets.iter().map(|d| d.name.clone()).zip(plan.bases.iter().cloned()).collect::<Vec<_>>(),
    )?;
    let hand_templates = templates.into_iter().map(|(id, t)| (id, t.sha256)).collect();
    Ok(Tables { notes, hand_templates })
}

/// `manifest.json`, last, atomically.
fn write_manifest(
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

/// Deletes `frames/dataset=*/split=*/part-*.parquet` files that are not in `keep`
/// (paths relative to `out`), and the folders left empty.
pub(super) fn remove_stale_shards(out: &Path, keep: &BTreeSet<&str>) -> Result<()> {
    let frames = out.join("frames");
    for rel in store::list_files(&frames)? {
        let parts: Vec<&str> = rel.split('/').collect();
        let &[dataset, split, name] = parts.as_slice() else { continue };
        let full = format!("frames/{rel}");
        if dataset.starts_with("dataset=")
            && split.starts_with("split=")
            && name.starts_with("part-")
            && name.ends_with(".parquet")
            && !keep.contains(full.as_str())
        {
            store::remove(&frames.join(&rel))?;
        }
    }
    if !store::is_remote(out) && frames.is_dir() {
        // folders left empty (an object store has no folders)
        for dataset in std::fs::read_dir(&frames).map_err(io(&frames))?.flatten() {
            if let Ok(splits) = std::fs::read_dir(dataset.path()) {
                for split in splits.flatten() {
                    let _ = std::fs::remove_dir(split.path()); // only when empty
                }
            }
            let _ = std::fs::remove_dir(dataset.path());
        }
    }
    Ok(())
}

/// Deletes `*.partial` files below `dir` (a crashed run's unfinished shards).
fn remove_partials(dir: &Path) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    let mut stack: Vec<PathBuf> = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(io(&d))? {
            let path = entry.map_err(io(&d))?.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "partial") {
                std::fs::remove_file(&path).map_err(io(&path))?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_config() -> PrepConfig {
        PrepConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/configs/sample.toml")).unwrap()
    }

    /// The first phase alone: every source listed, the hashes set, nothing written.
    #[test]
    fn plan_lists_every_sequence_and_hashes_the_hand_model() {
        let config = sample_config();
        let planned = plan(&config, &RunOptions::default()).unwrap();
        assert_eq!(planned.work.len(), 9);
        assert_eq!(planned.bases.len(), 3);
        assert_eq!(planned.bps_hashes.keys().collect::<Vec<_>>(), ["arctic", "grab", "hoi4d"]);
        assert_eq!(planned.output_hash, config.output_hash(&planned.hand_model_hash));
        // the left-hand fix changes the model's content and so both hashes
        let fixed = plan(&PrepConfig { left_shapedirs_fix: true, ..config.clone() }, &RunOptions::default()).unwrap();
        assert_ne!(fixed.hand_model_hash, planned.hand_model_hash);
        assert_ne!(fixed.output_hash, planned.output_hash);
        assert_eq!(fixed.work.len(), 9);
        // half the sequences in each of two shards, together all of them
        let halves: Vec<usize> = (0..2)
            .map(|i| plan(&config, &RunOptions { shard: Some((i, 2)), ..RunOptions::default() }).unwrap().work.len())
            .collect();
        assert_eq!(halves.iter().sum::<usize>(), 9);
    }

    #[test]
    fn plan_refuses_a_missing_root_and_a_repeated_dataset() {
        let mut config = sample_config();
        config.datasets[1].root = "/nonexistent/grab".into();
        let text = plan(&config, &RunOptions::default()).err().unwrap().to_string();
        assert!(text.contains("/nonexistent/grab"), "{text}");
        let mut twice = sample_config();
        twice.datasets.push(twice.datasets[0].clone());
        let text = plan(&twice, &RunOptions::default()).err().unwrap().to_string();
        assert!(text.contains("listed twice"), "{text}");
    }
}
