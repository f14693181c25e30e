//! `manidext merge`: the parts of a sharded prep (`prep --shard I/N`, one output each)
//! become one prep output, as if one unsharded prep had made it.
//!
//! Checked first, naming the first difference: every part is a finished prep output (its
//! manifest) of this schema version, made with the same settings (the config hash: every
//! key but `out`, `jobs` and the paths), hand model, embedding, BPS bases and hand
//! templates; the parts are shards `i/N` of one `N`, each `i` once and all of them there;
//! every sequence is in one part only and hashes to that part's `i`; every shard has the
//! size and SHA-256 its manifest lists.
//!
//! Then the shards are **copied** (a hard link when both folders are on one local file
//! system, a server-side copy within one bucket, else the bytes) under new names, each
//! (dataset, split) numbered on from part 0's shards through part N−1's;
//! `sequences.parquet` is the parts' rows with their `shard` renamed, sorted by id as prep
//! sorts them; `objects.parquet` and `hand_templates.parquet` are the union of the parts'
//! rows (a key twice must be the same row), sorted by key; `bps_basis.parquet` and
//! `hand_embedding.parquet` are part 0's (the same in every part, by hash). The manifest
//! comes last: until it is there the output is not a prep output (an earlier manifest in
//! the output folder is removed first).

use super::job::{MANIFEST, Manifest, MergedPart, Planned, id_hash, remove_stale_shards};
use super::sink::ShardRecord;
use crate::formats::{Error, Result};
use crate::store;
use arrow_array::{Array, ArrayRef, RecordBatch, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use schemas::tables::{hand_templates, objects, sequences};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// What a merge did.
#[derive(Clone, Debug)]
pub struct MergeSummary {
    pub parts: usize,
    pub sequences: usize,
    pub frames: u64,
    pub shards: usize,
    pub bytes: u64,
    pub seconds: f64,
}

fn bad(message: impl Into<String>) -> Error {
    Error::malformed("merge", message)
}

struct Part {
    dir: PathBuf,
    manifest: Manifest,
    manifest_sha256: String,
    index: u64,
    of: u64,
}

fn read_part(dir: &Path) -> Result<Part> {
    let path = dir.join(MANIFEST);
    let Some(bytes) = store::read_if_exists(&path)? else {
        return Err(bad(format!(
            "{} is not a finished prep output (no {MANIFEST}): run or resume its prep first",
            dir.display()
        )));
    };
    let manifest: Manifest =
        serde_json::from_slice(&bytes).map_err(|e| bad(format!("{}: not a prep manifest: {e}", path.display())))?;
    let Some(shard) = &manifest.shard_of else {
        return Err(bad(format!("{} is not a part of a sharded prep (it was made without --shard)", dir.display())));
    };
    let (i, n) = shard
        .split_once('/')
        .and_then(|(i, n)| Some((i.parse::<u64>().ok()?, n.parse::<u64>().ok()?)))
        .filter(|(i, n)| i < n)
        .ok_or_else(|| bad(format!("{}: shard_of {shard:?} is not I/N", path.display())))?;
    let manifest_sha256 = crate::hex::hex(&Sha256::digest(&bytes));
    Ok(Part { dir: dir.to_owned(), manifest, manifest_sha256, index: i, of: n })
}

/// The config as JSON without what may differ between the parts (output, threads, paths).
fn shaping_config(m: &Manifest) -> serde_json::Value {
    let mut v = serde_json::to_value(&m.config).expect("config serialises");
    if let Some(o) = v.as_object_mut() {
        for key in ["out", "jobs", "hand_model", "embedding"] {
            o.remove(key);
        }
        if let Some(serde_json::Value::Array(datasets)) = o.get_mut("datasets") {
            for d in datasets {
                if let Some(d) = d.as_object_mut() {
                    d.remove("root");
                }
            }
        }
    }
    v
}

/// The first place where two JSON values differ, as `key.path: a vs b`.
fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: &str) -> Option<String> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            keys.into_iter().find_map(|k| {
                let path = if at.is_empty() { k.clone() } else { format!("{at}.{k}") };
                match (x.get(k), y.get(k)) {
                    (Some(p), Some(q)) => first_difference(p, q, &path),
                    (p, q) => Some(format!("{path}: {} vs {}", show(p), show(q))),
                }
            })
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            x.iter().zip(y).enumerate().find_map(|(i, (p, q))| first_difference(p, q, &format!("{at}[{i}]")))
        }
        _ if a == b => None,
        _ => Some(format!("{at}: {a} vs {b}")),
    }
}

fn show(v: Option<&serde_json::Value>) -> String {
    v.map_or_else(|| "(unset)".to_owned(), |v| v.to_string())
}

/// Refuses parts that were not made alike, naming the first difference.
fn check_alike(parts: &[Part]) -> Result<()> {
    let first = &parts[0];
    for p in &parts[1..] {
        let (a, b) = (&first.manifest, &p.manifest);
        let differ = |what: &str, x: &dyn std::fmt::Display, y: &dyn std::fmt::Display| {
            let (x, y) = (x.to_string(), y.to_string());
            let values = if y.is_empty() { x } else { format!("{x} vs {y}") };
            bad(format!("{} and {} were not made alike: {what} {values}", first.dir.display(), p.dir.display()))
        };
        if let Some(d) = first_difference(&shaping_config(a), &shaping_config(b), "") {
            return Err(differ("config", &d, &""));
        }
        if a.planned != b.planned {
            return Err(differ(
                "the sources list other sequences:",
                &a.planned.as_ref().map_or("(unrecorded)".to_owned(), |p| format!("{} sequences", p.sequences)),
                &b.planned.as_ref().map_or("(unrecorded)".to_owned(), |p| format!("{} sequences", p.sequences)),
            ));
        }
        if a.hand_model_hash != b.hand_model_hash {
            return Err(differ("hand model hash", &a.hand_model_hash, &b.hand_model_hash));
        }
        if a.config_hash != b.config_hash {
            return Err(differ("config hash", &a.config_hash, &b.config_hash));
        }
        if a.embedding_hash != b.embedding_hash {
            return Err(differ("embedding hash", &a.embedding_hash, &b.embedding_hash));
        }
        if a.bps_basis != b.bps_basis {
            let d = first_difference(
                &serde_json::to_value(&a.bps_basis).expect("map"),
                &serde_json::to_value(&b.bps_basis).expect("map"),
                "",
            )
            .unwrap_or_default();
            return Err(differ("BPS basis", &d, &""));
        }
        for (id, hash) in &b.hand_templates {
            if let Some(known) = a.hand_templates.get(id)
                && known != hash
            {
                return Err(differ(&format!("hand template {id}"), known, hash));
            }
        }
    }
    Ok(())
}

/// Refuses a set of parts that is not N of N, each once.
fn check_complete(parts: &[Part]) -> Result<()> {
    let n = parts[0].of;
    let mut seen: BTreeMap<u64, &Path> = BTreeMap::new();
    for p in parts {
        if p.of != n {
            return Err(bad(format!(
                "{} is shard {}/{} but {} is of {n}",
                p.dir.display(),
                p.index,
                p.of,
                parts[0].dir.display()
            )));
        }
        if let Some(other) = seen.insert(p.index, &p.dir) {
            return Err(bad(format!("{} and {} are both shard {}/{n}", other.display(), p.dir.display(), p.index)));
        }
    }
    let missing: Vec<String> = (0..n).filter(|i| !seen.contains_key(i)).map(|i| format!("{i}/{n}")).collect();
    if !missing.is_empty() {
        return Err(bad(format!("{} of {n} parts given: shard {} missing", parts.len(), missing.join(", "))));
    }
    Ok(())
}

/// A whole table: its schema and batches (none when it has no rows).
fn read_table(path: &Path) -> Result<(arrow_schema::SchemaRef, Vec<RecordBatch>)> {
    let bytes = store::read(path)?;
    let malformed = |e: parquet::errors::ParquetError| Error::malformed("parquet", e.to_string()).in_file(path);
    let builder = ParquetRecordBatchReaderBuilder::try_new(bytes).map_err(malformed)?;
    let schema = builder.schema().clone();
    let batches = builder
        .build()
        .map_err(malformed)?
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::malformed("parquet", e.to_string()).in_file(path))?;
    Ok((schema, batches))
}

fn concat(path: &Path, schema: &arrow_schema::SchemaRef, batches: &[RecordBatch]) -> Result<RecordBatch> {
    arrow_select::concat::concat_batches(schema, batches)
        .map_err(|e| Error::malformed("parquet", e.to_string()).in_file(path))
}

fn strings<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a StringArray> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<StringArray>())
        .ok_or_else(|| Error::malformed("parquet", format!("no string column {name}")).in_file(path))
}

fn take(batch: &RecordBatch, rows: &[u32], path: &Path) -> Result<RecordBatch> {
    arrow_select::take::take_record_batch(batch, &UInt32Array::from(rows.to_vec()))
        .map_err(|e| Error::malformed("parquet", e.to_string()).in_file(path))
}

/// The union of the parts' rows of a keyed table, sorted by key; a key twice must be the
/// same row.
fn union_by_key(
    parts: &[Part],
    file: &str,
    key: &dyn Fn(&RecordBatch, usize) -> Result<String>,
) -> Result<RecordBatch> {
    let mut batches = Vec::new();
    let mut schema = None;
    for p in parts {
        let (s, b) = read_table(&p.dir.join(file))?;
        schema.get_or_insert(s);
        batches.extend(b);
    }
    let path = parts[0].dir.join(file);
    let all = concat(&path, &schema.expect("at least one part"), &batches)?;
    let mut chosen: BTreeMap<String, u32> = BTreeMap::new();
    for r in 0..all.num_rows() {
        let k = key(&all, r)?;
        match chosen.get(&k) {
            Some(&first) if all.slice(first as usize, 1) != all.slice(r, 1) => {
                return Err(bad(format!("{file}: two parts hold different rows for {k}")));
            }
            Some(_) => {}
            None => {
                chosen.insert(k, r as u32);
            }
        }
    }
    take(&all, &chosen.into_values().collect::<Vec<_>>(), &path)
}

/// Merges `parts` (prep outputs of `--shard i/N`, local or `s3://`) into `out`.
pub fn merge(parts: &[PathBuf], out: &Path, progress: &mut dyn FnMut(&str)) -> Result<MergeSummary> {
    let started = Instant::now();
    if parts.is_empty() {
        return Err(bad("no parts given"));
    }
    let mut parts: Vec<Part> = parts.iter().map(|p| read_part(p)).collect::<Result<_>>()?;
    let target = resolved(out);
    for p in &parts {
        let part = resolved(&p.dir);
        if target.starts_with(&part) || part.starts_with(&target) {
            return Err(bad(format!(
                "the output {} is, holds or lies inside the part {}: merge into a folder of its own",
                out.display(),
                p.dir.display()
            )));
        }
        if p.manifest.schema_version != schemas::SCHEMA_VERSION {
            return Err(bad(format!(
                "{} has schema version {} but this build writes {}: prep the parts again with this version",
                p.dir.display(),
                p.manifest.schema_version,
                schemas::SCHEMA_VERSION
            )));
        }
    }
    check_complete(&parts)?;
    check_alike(&parts)?;
    parts.sort_by_key(|p| p.index);
    let n = parts[0].of;

    // together, every sequence the sources list: each once, in the part its id hashes to
    let Some(planned) = parts[0].manifest.planned.clone() else {
        return Err(bad(format!(
            "{} does not record the sequences its sources list (made before `planned` existed): prep it again",
            parts[0].dir.display()
        )));
    };
    let mut owner: BTreeMap<String, &Path> = BTreeMap::new();
    for p in &parts {
        let ids =
            p.manifest.shards.iter().flat_map(|s| s.sequences.iter()).chain(p.manifest.skipped.iter().map(|s| &s.id));
        for id in ids {
            if let Some(other) = owner.insert(id.clone(), &p.dir) {
                return Err(bad(format!("{id} is in two parts: {} and {}", other.display(), p.dir.display())));
            }
            if id_hash(id) % n != p.index {
                return Err(bad(format!(
                    "{id} is in {} (shard {}/{n}) but its id hashes to shard {}/{n}",
                    p.dir.display(),
                    p.index,
                    id_hash(id) % n
                )));
            }
        }
    }

    let found = Planned::of(owner.keys().map(String::as_str));
    if found != planned {
        return Err(bad(format!(
            "the parts hold {} sequences (kept or skipped) but their sources list {}: a part is incomplete",
            found.sequences, planned.sequences
        )));
    }

    // the new shard names: each (dataset, split) numbered on through the parts
    let mut next: BTreeMap<String, u32> = BTreeMap::new();
    let mut renamed: Vec<BTreeMap<String, String>> = Vec::new();
    let mut copies: Vec<(PathBuf, PathBuf, ShardRecord)> = Vec::new();
    for p in &parts {
        let mut names = BTreeMap::new();
        let mut shards = p.manifest.shards.clone();
        shards.sort_by(|a, b| a.path.cmp(&b.path));
        for s in shards {
            let (folder, _) =
                s.path.rsplit_once('/').filter(|(f, _)| f.starts_with("frames/dataset=")).ok_or_else(|| {
                    bad(format!("{}: shard path {:?} is not frames/dataset=D/split=S/…", p.dir.display(), s.path))
                })?;
            let k = next.entry(folder.to_owned()).or_insert(0);
            let new = format!("{folder}/part-{k:05}.parquet");
            *k += 1;
            names.insert(s.path.clone(), new.clone());
            copies.push((p.dir.join(&s.path), out.join(&new), ShardRecord { path: new, ..s }));
        }
        renamed.push(names);
    }

    if !store::is_remote(out) {
        std::fs::create_dir_all(out).map_err(|error| Error::Io { path: out.to_owned(), error })?;
    }
    store::remove(&out.join(MANIFEST))?;
    progress(&format!("checked {} parts; copying {} shards", parts.len(), copies.len()));
    {
        use rayon::prelude::*;
        copies.par_iter().try_for_each(|(from, to, record)| -> Result<()> {
            let size = store::size(from)?;
            if size != Some(record.bytes) {
                return Err(bad(format!(
                    "{}: {} bytes, but its manifest lists {}",
                    from.display(),
                    size.map_or_else(|| "no file".to_owned(), |s| s.to_string()),
                    record.bytes
                )));
            }
            if store::sha256(from)? != record.sha256 {
                return Err(bad(format!("{}: its SHA-256 is not the one its manifest lists", from.display())));
            }
            store::copy(from, to)
        })?;
    }
    let keep: BTreeSet<&str> = copies.iter().map(|(_, _, r)| r.path.as_str()).collect();
    remove_stale_shards(out, &keep)?;

    // sequences: the parts' rows with their shards renamed, sorted by id
    let mut batches = Vec::new();
    let mut schema = None;
    for (p, names) in parts.iter().zip(&renamed) {
        let path = p.dir.join("sequences.parquet");
        let (s, table) = read_table(&path)?;
        schema.get_or_insert(s);
        for b in table {
            let shards = strings(&b, sequences::SHARD, &path)?;
            let mut values = Vec::with_capacity(b.num_rows());
            for r in 0..b.num_rows() {
                let old = shards.value(r);
                let new = names
                    .get(old)
                    .ok_or_else(|| bad(format!("{}: shard {old} is not in its manifest", path.display())))?;
                values.push(new.clone());
            }
            let index = b.schema().index_of(sequences::SHARD).expect("checked above");
            let mut columns: Vec<ArrayRef> = b.columns().to_vec();
            columns[index] = Arc::new(StringArray::from(values));
            batches.push(
                RecordBatch::try_new(b.schema(), columns)
                    .map_err(|e| Error::malformed("parquet", e.to_string()).in_file(&path))?,
            );
        }
    }
    let path = parts[0].dir.join("sequences.parquet");
    let all = concat(&path, &schema.expect("at least one part"), &batches)?;
    let ids = strings(&all, sequences::SEQUENCE_ID, &path)?;
    let mut order: Vec<u32> = (0..all.num_rows() as u32).collect();
    order.sort_by(|&a, &b| ids.value(a as usize).cmp(ids.value(b as usize)));
    let rows = all.num_rows();
    let listed: usize = parts.iter().map(|p| p.manifest.sequences).sum();
    if rows != listed {
        return Err(bad(format!("the parts' sequences.parquet hold {rows} rows but their manifests list {listed}")));
    }
    super::tables::write_table(&out.join("sequences.parquet"), take(&all, &order, &path)?)?;

    let objects = union_by_key(&parts, "objects.parquet", &|b, r| {
        let p = Path::new("objects.parquet");
        Ok(format!("{}/{}", strings(b, objects::DATASET, p)?.value(r), strings(b, objects::OBJECT_ID, p)?.value(r)))
    })?;
    super::tables::write_table(&out.join("objects.parquet"), objects)?;
    let templates = union_by_key(&parts, "hand_templates.parquet", &|b, r| {
        Ok(strings(b, hand_templates::TEMPLATE_ID, Path::new("hand_templates.parquet"))?.value(r).to_owned())
    })?;
    super::tables::write_table(&out.join("hand_templates.parquet"), templates)?;
    for file in ["bps_basis.parquet", "hand_embedding.parquet"] {
        store::copy(&parts[0].dir.join(file), &out.join(file))?;
    }

    // the manifest, last
    let first = &parts[0].manifest;
    let mut config = first.config.clone();
    config.out = out.to_owned();
    let mut inputs: Vec<_> = parts.iter().flat_map(|p| p.manifest.inputs.iter().cloned()).collect();
    inputs.sort_by(|a, b| a.path.cmp(&b.path));
    inputs.dedup();
    let mut skipped: Vec<_> = parts.iter().flat_map(|p| p.manifest.skipped.iter().cloned()).collect();
    skipped.sort_by(|a, b| a.id.cmp(&b.id));
    // prep writes its notes in sequence order, each beginning with the id
    let mut notes: Vec<String> = parts.iter().flat_map(|p| p.manifest.notes.iter().cloned()).collect();
    notes.sort_by(|a, b| a.split(": ").next().cmp(&b.split(": ").next()));
    let mut hand_templates = BTreeMap::new();
    for p in &parts {
        hand_templates.extend(p.manifest.hand_templates.clone());
    }
    let mut shards: Vec<ShardRecord> = copies.into_iter().map(|(_, _, r)| r).collect();
    shards.sort_by(|a, b| a.path.cmp(&b.path));
    let manifest = Manifest {
        schema_version: first.schema_version.clone(),
        config,
        config_hash: first.config_hash.clone(),
        embedding_hash: first.embedding_hash.clone(),
        hand_model_hash: first.hand_model_hash.clone(),
        hand_templates,
        bps_basis: first.bps_basis.clone(),
        shard_of: None,
        sequences: rows,
        frames: parts.iter().map(|p| p.manifest.frames).sum(),
        inputs,
        shards,
        skipped,
        notes,
        planned: Some(planned),
        merged_from: parts
            .iter()
            .map(|p| MergedPart {
                path: p.dir.to_string_lossy().into_owned(),
                shard_of: format!("{}/{}", p.index, p.of),
                manifest_sha256: p.manifest_sha256.clone(),
            })
            .collect(),
    };
    store::write_atomic(&out.join(MANIFEST), &serde_json::to_vec_pretty(&manifest).expect("manifest serialises"))?;
    Ok(MergeSummary {
        parts: parts.len(),
        sequences: manifest.sequences,
        frames: manifest.frames,
        shards: manifest.shards.len(),
        bytes: manifest.shards.iter().map(|s| s.bytes).sum(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// A location for comparing: a local path absolute, `.` and `..` resolved, symbolic links
/// followed as far as it exists; an `s3://` URL as it is.
fn resolved(p: &Path) -> PathBuf {
    if store::is_remote(p) {
        return p.to_owned();
    }
    let absolute = std::path::absolute(p).unwrap_or_else(|_| p.to_owned());
    let mut clean = PathBuf::new();
    for c in absolute.components() {
        match c {
            std::path::Component::ParentDir => {
                clean.pop();
            }
            std::path::Component::CurDir => {}
            other => clean.push(other),
        }
    }
    // the longest existing ancestor, with its links followed
    let mut rest = Vec::new();
    let mut head = clean.clone();
    while !head.exists() {
        match (head.file_name().map(|n| n.to_owned()), head.parent().map(Path::to_path_buf)) {
            (Some(name), Some(parent)) => {
                rest.push(name);
                head = parent;
            }
            _ => break,
        }
    }
    let mut out = std::fs::canonicalize(&head).unwrap_or(head);
    for name in rest.into_iter().rev() {
        out.push(name);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_difference_is_named_with_its_key() {
        let a = serde_json::json!({"fps": 30, "datasets": [{"name": "grab", "fps": 30}], "x": 1});
        let b = serde_json::json!({"fps": 30, "datasets": [{"name": "grab", "fps": 60}]});
        assert_eq!(first_difference(&a, &b, "").unwrap(), "datasets[0].fps: 30 vs 60");
        let c = serde_json::json!({"fps": 30, "datasets": [{"name": "grab", "fps": 30}]});
        assert_eq!(first_difference(&a, &c, "").unwrap(), "x: 1 vs (unset)");
        assert_eq!(first_difference(&a, &a, ""), None);
    }
}
