//! The journal a run starts from (with `--resume`, the interrupted run's verified shards),
//! and the leftovers of earlier runs removed: stale shards and `*.partial` files.

use super::plan::Plan;
use super::{JOURNAL, Journal, NO_CONTACT, RunOptions};
use crate::formats::{Error, Result};
use crate::prep::sink::io;
use crate::store;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The journal this run starts from: with `--resume`, the interrupted run's verified
/// shards (each shard stream's verified prefix) and what they hold; otherwise empty.
/// Leftover `*.partial` files are removed either way.
pub(super) fn resume_journal(
    plan: &Plan,
    out: &Path,
    options: &RunOptions,
    note: &mut dyn FnMut(&str),
) -> Result<Journal> {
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

/// Deletes `frames/dataset=*/split=*/part-*.parquet` files that are not in `keep`
/// (paths relative to `out`), and the folders left empty.
pub(in crate::prep) fn remove_stale_shards(out: &Path, keep: &BTreeSet<&str>) -> Result<()> {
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
