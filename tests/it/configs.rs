//! The configs shipped in `data/configs/`: every one parses and validates (prep configs as
//! `PrepConfig`, `*stage*.toml` as `TrainConfig`), opens with a one-line header, and the
//! paper-table variants change only what their table row changes: Tab. 3's World Coord, Part
//! Label and Vertex Coord keep the sample's prep settings but `frame` or `correspondence`, and ManiDext's stage-2
//! settings (`stage2_manidext.toml`) and stage 1's defaults; Tab. 4 keeps ManiDext's stage
//! 2 on HOI4D. Each stage config reads the prep output its prep config writes.

use std::path::{Path, PathBuf};

use pipeline::embed::Correspondence;
use pipeline::prep::config::PrepConfig;
use pipeline::stages::canon::Frame;
use train::run::config::TrainConfig;

fn configs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/configs")
}

fn train_config(name: &str) -> TrainConfig {
    TrainConfig::load(&configs_dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn prep_config(name: &str) -> PrepConfig {
    PrepConfig::load(&configs_dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// `data` of a stage config (resolved against data/configs/) as a path from the repository root.
fn data_from_root(config: &TrainConfig) -> PathBuf {
    let data = config.data.as_ref().expect("a table config names its data");
    let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut parts: Vec<std::path::Component> = Vec::new();
    for c in data.strip_prefix(&repo).expect("data under the repository").components() {
        match c {
            std::path::Component::ParentDir => {
                parts.pop();
            }
            std::path::Component::CurDir => {}
            other => parts.push(other),
        }
    }
    parts.iter().collect()
}

#[test]
fn every_shipped_config_parses_validates_and_says_what_it_is() {
    let mut names: Vec<String> = std::fs::read_dir(configs_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".toml"))
        .collect();
    names.sort();
    assert!(names.len() >= 18, "{names:?}");
    for name in &names {
        let text = std::fs::read_to_string(configs_dir().join(name)).unwrap();
        let header = text.lines().next().unwrap_or("");
        assert!(header.starts_with("# ") && header.len() > 10, "{name}: no one-line header");
        if name.starts_with("tab3") {
            assert!(header.starts_with("# Tab. 3 "), "{name}: {header}");
        }
        if name.starts_with("tab4") || name == "hoi4d_cams.toml" {
            assert!(header.starts_with("# Tab. 4 "), "{name}: {header}");
        }
        if name.contains("stage") {
            train_config(name).validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        } else {
            let config = prep_config(name);
            assert!(!config.datasets.is_empty(), "{name}: no dataset");
        }
    }
}

#[test]
fn tab3_variants_change_only_the_frame_or_the_hand_representation() {
    let sample = prep_config("sample.toml");
    let manidext = train_config("stage2_manidext.toml");
    for (variant, correspondence, frame) in [
        ("tab3_world", Correspondence::Geodesic, Frame::World),
        ("tab3_parts", Correspondence::Parts, Frame::Object),
        ("tab3_vertex", Correspondence::Vertex, Frame::Object),
    ] {
        let prep = prep_config(&format!("{variant}.prep.toml"));
        assert_eq!((prep.correspondence, prep.frame), (correspondence, frame));
        assert_eq!(prep.out, Path::new("out").join(variant));
        // the sample's settings, its ARCTIC and GRAB entries (the paper's Tab. 3 is on ARCTIC)
        let mut expected = sample.clone();
        expected.out = prep.out.clone();
        expected.correspondence = correspondence;
        expected.frame = frame;
        expected.datasets.retain(|d| d.name != "hoi4d");
        assert_eq!(prep, expected, "{variant}.prep.toml");

        let stage1 = train_config(&format!("{variant}.stage1.toml"));
        assert_eq!(data_from_root(&stage1), prep.out);
        assert_eq!(TrainConfig { data: None, ..stage1 }, TrainConfig::default(), "{variant}: stage 1 at METHOD.md's");

        let stage2 = train_config(&format!("{variant}.stage2.toml"));
        assert_eq!(data_from_root(&stage2), prep.out);
        assert_eq!(TrainConfig { data: manidext.data.clone(), ..stage2 }, manidext, "{variant}: ManiDext's stage 2");
    }
}

#[test]
fn tab4_is_manidext_on_cams_hoi4d_pliers_and_scissors() {
    let prep = prep_config("hoi4d_cams.toml");
    assert_eq!(prep.datasets.len(), 1);
    let hoi4d = &prep.datasets[0];
    assert_eq!(hoi4d.name, "hoi4d");
    assert_eq!(hoi4d.categories.as_deref(), Some(&["pliers".to_owned(), "scissors".to_owned()][..]));
    // FORMATS.md's test instances: pliers N07 N11 N40, scissors N15 N24 N43
    let tests: Vec<&str> = hoi4d.test_instances.iter().flatten().map(String::as_str).collect();
    assert_eq!(tests, ["pliers/N07", "pliers/N11", "pliers/N40", "scissors/N15", "scissors/N24", "scissors/N43"]);
    let manidext = train_config("stage2_manidext.toml");
    for stage in [1, 2] {
        let config = train_config(&format!("tab4_hoi4d.stage{stage}.toml"));
        assert_eq!(data_from_root(&config), prep.out);
        assert_eq!(config.validation_split, "test", "CAMS' split has no val");
        let base = if stage == 1 { TrainConfig::default() } else { manidext.clone() };
        assert_eq!(
            TrainConfig { data: base.data.clone(), validation_split: base.validation_split.clone(), ..config },
            base
        );
    }
}
