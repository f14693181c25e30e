//! The prep configuration (TOML, `data/configs/*.toml`); CLI flags override it and the
//! resolved result goes into the manifest. Dataset roots and the hand-model folder are
//! relative to the config file; `out` is relative to the working directory.

use crate::embed::{Correspondence, EmbedConfig};
use crate::stages::canon::Frame;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// `arctic`, `grab` or `hoi4d`.
    pub name: String,
    pub root: PathBuf,
    /// Subjects whose sequences form the test split (ARCTIC; GRAB with `split = "subject"`).
    #[serde(default = "default_test_subjects")]
    pub test_subjects: Vec<String>,
    /// BPS ball radius in metres (ARCTIC 0.3, GRAB and HOI4D 0.1).
    pub bps_radius: f64,
    /// Target frame rate; must divide the source rate. Default: GRAB 30 (from 120), the
    /// others their source rate.
    #[serde(default)]
    pub fps: Option<f64>,
    /// Source rate where the files do not state it (HOI4D; default 15, the rate HOI4D
    /// extracts its video frames at).
    #[serde(default)]
    pub source_fps: Option<f64>,
    /// GRAB: `subject` (default; `test_subjects` are test) or `object` (GRAB's own object
    /// split, `test_objects` / `val_objects`). HOI4D: `lists` (default; the CAMS list files
    /// where present, else `test_instances`) or `instance`.
    #[serde(default)]
    pub split: Option<String>,
    /// GRAB object split (default: GRAB's `grab_preprocessing.py` lists).
    #[serde(default)]
    pub test_objects: Option<Vec<String>>,
    #[serde(default)]
    pub val_objects: Option<Vec<String>>,
    /// HOI4D: `category/instance` entries forming the test split (default FORMATS.md's).
    #[serde(default)]
    pub test_instances: Option<Vec<String>>,
    /// GRAB: radians allowed between the decoded PCA pose and `fullpose` (default 1e-4).
    #[serde(default)]
    pub pose_tolerance: Option<f64>,
    /// HOI4D: radians above which an articulation residual is reported (default 1e-3).
    #[serde(default)]
    pub articulation_tolerance: Option<f64>,
    /// GRAB: pose a hand whose personalised template (`vtemp`) is missing with MANO's mean
    /// shape instead of stopping (default false: a missing template is an error). Said in
    /// the manifest's notes, the summary and `sequences.shape_source`.
    #[serde(default)]
    pub allow_mean_shape: bool,
    /// HOI4D: only these categories (`["pliers", "scissors"]`, Tab. 4); default: every
    /// `<category>_meta.torch` found. Left out of the serialised config when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub categories: Option<Vec<String>>,
}

impl DatasetConfig {
    /// An entry with the defaults of METHOD.md for `name`.
    pub fn new(name: &str, root: PathBuf) -> DatasetConfig {
        DatasetConfig {
            name: name.into(),
            root,
            test_subjects: default_test_subjects(),
            bps_radius: if name == "arctic" { 0.3 } else { 0.1 },
            fps: None,
            source_fps: None,
            split: None,
            test_objects: None,
            val_objects: None,
            test_instances: None,
            pose_tolerance: None,
            articulation_tolerance: None,
            allow_mean_shape: false,
            categories: None,
        }
    }
}

fn default_test_subjects() -> Vec<String> {
    vec!["s10".into()]
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrepConfig {
    pub out: PathBuf,
    pub hand_model: PathBuf,
    /// Negate the x component of the left hand's `shapedirs` (the known MANO bug fix).
    /// Off by default: ARCTIC, GRAB and Text2HOI fitted their betas without it.
    pub left_shapedirs_fix: bool,
    /// A precomputed `hand_embedding.parquet`; none: computed and cached in `out`.
    pub embedding: Option<PathBuf>,
    /// Worker threads (0: all cores). Does not change the output.
    pub jobs: usize,
    pub shard_target_mb: f64,
    pub row_group_mb: f64,
    /// Metres; a frame is in contact when either hand is closer.
    pub contact_threshold: f64,
    pub clip_margin: usize,
    /// σ_c of the contact probability, metres.
    pub contact_sigma: f64,
    pub bps_seed: u64,
    /// The hand representation of E: `geodesic` (default), `parts` or `vertex` (Tab. 3;
    /// `embed::Correspondence`). Left out of the serialised config when geodesic, so that
    /// outputs made before the key existed keep their hashes.
    #[serde(skip_serializing_if = "Correspondence::is_geodesic")]
    pub correspondence: Correspondence,
    /// The frame of the hands and ψ: `object` (default, the paper's §4.3) or `world`
    /// (Tab. 3's World Coord; `canon::Frame`). Left out of the serialised config when
    /// object, so that outputs made before the key existed keep their hashes.
    #[serde(skip_serializing_if = "Frame::is_object")]
    pub frame: Frame,
    /// The geodesic embedding's optimisation (unused by `parts` and `vertex`).
    pub embedding_config: EmbedConfig,
    #[serde(rename = "dataset")]
    pub datasets: Vec<DatasetConfig>,
}

impl Default for PrepConfig {
    fn default() -> Self {
        PrepConfig {
            out: "out/sample".into(),
            hand_model: "../hand_model".into(),
            left_shapedirs_fix: false,
            embedding: None,
            jobs: 0,
            shard_target_mb: 256.0,
            row_group_mb: 64.0,
            contact_threshold: 0.005,
            clip_margin: 0,
            contact_sigma: 0.01,
            bps_seed: 0,
            correspondence: Correspondence::Geodesic,
            frame: Frame::Object,
            embedding_config: EmbedConfig::default(),
            datasets: Vec::new(),
        }
    }
}

impl PrepConfig {
    /// Reads a TOML file and resolves its relative paths against the file's folder.
    pub fn load(path: &Path) -> Result<PrepConfig, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut config: PrepConfig = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &Path| {
            let p = expand(p);
            if variable(&p).is_some() {
                return p; // unset: left for a flag to replace (`unset_variables` names it)
            }
            let p = crate::store::location(&p).unwrap_or_else(|_| p.to_owned());
            if p.is_absolute() || crate::store::is_remote(&p) { p } else { base.join(p) }
        };
        config.hand_model = resolve(&config.hand_model);
        config.embedding = config.embedding.as_deref().map(resolve);
        for d in &mut config.datasets {
            d.root = resolve(&d.root);
        }
        Ok(config)
    }

    /// The paths still written as `${NAME}` (the variable was not set when the config was
    /// loaded, and no flag replaced them), as (the setting, its flag, NAME).
    pub fn unset_variables(&self) -> Vec<(String, &'static str, String)> {
        let mut out = Vec::new();
        let mut check = |what: String, flag: &'static str, p: &Path| {
            if let Some((name, _)) = variable(p) {
                out.push((what, flag, name.to_owned()));
            }
        };
        check("hand_model".into(), "--hand-model DIR", &self.hand_model);
        if let Some(e) = &self.embedding {
            check("embedding".into(), "--embedding FILE", e);
        }
        for d in &self.datasets {
            check(format!("dataset {}'s root", d.name), "--input DIR", &d.root);
        }
        out
    }

    /// The entry of dataset `name`.
    pub fn dataset(&self, name: &str) -> Option<&DatasetConfig> {
        self.datasets.iter().find(|d| d.name == name)
    }

    /// Hash of the config's part of what shapes the output (not `out`, `jobs`, nor
    /// paths); [`output_hash`](Self::output_hash) adds the hand model's content.
    pub fn settings_hash(&self) -> String {
        let mut shaping = self.clone();
        shaping.out = PathBuf::new();
        shaping.jobs = 0;
        shaping.hand_model = PathBuf::new();
        shaping.embedding = None;
        for d in &mut shaping.datasets {
            d.root = PathBuf::new();
        }
        let json = serde_json::to_string(&shaping).expect("config serialises");
        Sha256::digest(json.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Hash of everything that shapes the output besides the input data: the settings and
    /// the hand model's content (`HandModels::content_hash`, fix applied).
    pub fn output_hash(&self, hand_model_hash: &str) -> String {
        let both = format!("{}:{hand_model_hash}", self.settings_hash());
        Sha256::digest(both.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// A path that begins with `${NAME}` (`root = "${ARCTIC_ROOT}"`, `"${DATA}/grab"`): NAME
/// and the rest after it.
fn variable(p: &Path) -> Option<(&str, &str)> {
    let (name, rest) = p.to_str()?.strip_prefix("${")?.split_once('}')?;
    let ok = !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    // `${NAME}` is a whole first component: `${NAME}x` is not a variable
    let rest = if rest.is_empty() { Some(rest) } else { rest.strip_prefix('/') };
    ok.then_some(())?;
    Some((name, rest?))
}

/// `${NAME}` at a path's start replaced by the environment variable NAME, when it is set
/// and not empty; otherwise the path as written. A relative value is taken from the working
/// directory, as a shell would (not from the config's folder).
fn expand(p: &Path) -> PathBuf {
    let Some((name, rest)) = variable(p) else { return p.to_owned() };
    match std::env::var_os(name) {
        Some(value) if !value.is_empty() => {
            let value = PathBuf::from(value);
            let value = if value.is_relative() {
                std::env::current_dir().map(|d| d.join(&value)).unwrap_or(value)
            } else {
                value
            };
            if rest.is_empty() { value } else { value.join(rest) }
        }
        _ => p.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_variable_is_a_whole_first_component() {
        let v = |s: &str| variable(Path::new(s)).map(|(n, r)| (n.to_owned(), r.to_owned()));
        assert_eq!(v("${ARCTIC_ROOT}"), Some(("ARCTIC_ROOT".into(), "".into())));
        assert_eq!(v("${DATA}/grab/s1"), Some(("DATA".into(), "grab/s1".into())));
        assert_eq!(v("${DATA}grab"), None);
        assert_eq!(v("data/${DATA}"), None);
        assert_eq!(v("${}"), None);
        assert_eq!(v("${A-B}/x"), None);
        assert_eq!(v("$DATA/x"), None);
        // an unset variable stays as written (the name is one no environment sets)
        let unset = Path::new("${MANIDEXT_TEST_SURELY_UNSET_9F3}/x");
        assert_eq!(expand(unset), unset);
    }
}
