//! The plan: the hand models loaded, every configured source opened and listed, the
//! sequences this run (its `--shard`) takes, and the hashes that identify the output.

use super::{Planned, RunOptions};
use crate::datasets::{RawSequence, SequenceInfo, arctic, grab, hoi4d};
use crate::formats::{Error, Result};
use crate::hand::{HandModels, LoadOptions};
use crate::prep::config::{DatasetConfig, PrepConfig};
use crate::stages::bps::Basis;
use crate::stages::object::ObjectModel;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Stable hash of a sequence id (for `--shard`).
pub fn id_hash(id: &str) -> u64 {
    let d = Sha256::digest(id.as_bytes());
    u64::from_le_bytes(d[..8].try_into().expect("8 bytes"))
}

/// One configured dataset.
pub(super) enum Source {
    Arctic(arctic::Arctic, Vec<arctic::SequenceRef>, Vec<SequenceInfo>, Option<f64>),
    Grab(grab::Grab),
    Hoi4d(hoi4d::Hoi4d),
}

impl Source {
    pub(super) fn open(d: &DatasetConfig) -> Result<Source> {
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

    pub(super) fn sequences(&self) -> &[SequenceInfo] {
        match self {
            Source::Arctic(_, _, infos, _) => infos,
            Source::Grab(g) => g.sequences(),
            Source::Hoi4d(h) => h.sequences(),
        }
    }

    /// Loads the `index`-th of [`sequences`](Self::sequences).
    pub(super) fn load(&self, index: usize, hands: &HandModels) -> Result<RawSequence> {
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

    pub(super) fn object(&self, name: &str) -> Result<Arc<ObjectModel>> {
        match self {
            Source::Arctic(a, ..) => a.object(name),
            Source::Grab(g) => g.object(name),
            Source::Hoi4d(h) => h.object(name),
        }
    }
}

pub(super) struct Work {
    pub(super) dataset: usize,
    /// Position in the source's sequence list.
    pub(super) index: usize,
    pub(super) info: SequenceInfo,
}

/// What a run will do, known before any expensive work: the hand models, every source
/// opened and listed (so a missing folder or a bad model fails at once), the sequences
/// to process and the hashes that identify the output.
pub(super) struct Plan {
    pub(super) hands: HandModels,
    pub(super) sources: Vec<Source>,
    pub(super) bases: Vec<Basis>,
    pub(super) work: Vec<Work>,
    pub(super) bps_hashes: BTreeMap<String, String>,
    pub(super) hand_model_hash: String,
    /// Config settings and hand model together (`PrepConfig::output_hash`).
    pub(super) output_hash: String,
    pub(super) planned: Planned,
}

/// Loads the hand models, opens and lists every source, checks the ids are unique.
pub(super) fn plan(config: &PrepConfig, options: &RunOptions) -> Result<Plan> {
    let unset = config.unset_variables();
    if !unset.is_empty() {
        let each: Vec<String> = unset
            .iter()
            .map(|(what, flag, name)| format!("{what} is ${{{name}}}, and {name} is not set: set it or give {flag}"))
            .collect();
        return Err(Error::malformed("config", each.join("; ")));
    }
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
        if hands.is_stand_in() && !crate::datasets::made_with_stand_in(&dataset.root) {
            return Err(Error::malformed(
                "prep",
                format!(
                    "{} is the stand-in hand, not MANO, and {} ({}) was not made with it (no {} file): \
                     give the MANO models' folder with --hand-model DIR (config key hand_model)",
                    config.hand_model.display(),
                    dataset.root.display(),
                    dataset.name,
                    crate::datasets::STAND_IN_MARKER
                ),
            ));
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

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
