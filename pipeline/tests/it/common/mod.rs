//! Shared helpers: fixture paths and the facts `data/make_fixtures.py` recorded with numpy.

use std::path::PathBuf;

pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

pub fn bytes(rel: &str) -> Vec<u8> {
    std::fs::read(fixture(rel)).unwrap_or_else(|e| panic!("fixture {rel}: {e}"))
}

pub fn expected() -> serde_json::Value {
    serde_json::from_slice(&bytes("expected.json")).expect("expected.json parses")
}

/// A path under the repository's `data/` (the embedded sample, the hand model).
pub fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data").join(rel)
}

/// `data/sample_facts.json`, recorded by `data/make_sample.py`.
pub fn sample_facts() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(data("sample_facts.json")).expect("sample_facts.json")).expect("parses")
}

/// The embedded stand-in hand model, both sides.
pub fn sample_hands() -> pipeline::hand::HandModels {
    pipeline::hand::HandModels::load_dir(&data("hand_model"), &pipeline::hand::LoadOptions::default())
        .expect("data/hand_model loads")
}

pub fn f64s(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect()
}

pub fn rows3(v: &serde_json::Value) -> Vec<[f64; 3]> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|r| {
            let r = f64s(r);
            [r[0], r[1], r[2]]
        })
        .collect()
}

pub fn assert_close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y} (tolerance {tol})");
    }
}

/// A folder of the real research data in `../shared/data/` beside the repository
/// (`MANIDEXT_REAL_DATA` names another place), or `None` with a one-line message saying the
/// test is skipped. The data is licensed for research and never copied into the project.
pub fn real_data(name: &str) -> Option<PathBuf> {
    let base = std::env::var_os("MANIDEXT_REAL_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    let dir = base.join(name);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: no real data at {} (set MANIDEXT_REAL_DATA)", dir.display());
        None
    }
}
