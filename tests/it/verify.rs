//! `manidext verify` on the embedded ARCTIC sample: the stored hands pose to the raw hands the
//! reader poses (within 1e-6 m, every present hand compared), and an object pose moved by
//! 1 cm in one raw file, in the middle of its clip, is found in that sequence alone (exit 4).

use crate::common;
use common::{copy_dir, repo, sample_root};
use std::path::Path;
use std::process::Command;

fn verify(args: &[&str]) -> (Option<i32>, serde_json::Value) {
    let json = std::env::temp_dir().join(format!("manidext-verify-{}-{}.json", std::process::id(), args.len()));
    let out = Command::new(env!("CARGO_BIN_EXE_manidext"))
        .arg("verify")
        .args(args)
        .args(["--json", json.to_str().unwrap()])
        .output()
        .unwrap();
    eprintln!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let report = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let _ = std::fs::remove_file(&json);
    (out.status.code(), report)
}

/// Adds `delta` to value `k` (of 7: angle, axis-angle, translation) of frame `frame` of an
/// ARCTIC `.object.npy` (float32, (T, 7), npy 1.0 header).
fn nudge_object(file: &Path, frame: usize, k: usize, delta: f32) {
    let mut bytes = std::fs::read(file).unwrap();
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    let start = 10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let at = start + 4 * (7 * frame + k);
    let v = f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) + delta;
    bytes[at..at + 4].copy_from_slice(&v.to_le_bytes());
    std::fs::remove_file(file).unwrap();
    std::fs::write(file, bytes).unwrap();
}

#[test]
fn verify_passes_on_the_sample_and_finds_a_moved_object() {
    let dir = std::env::temp_dir().join(format!("manidext-verify-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("out");
    let cfg = repo().join("data/configs/check.toml");
    let prep = Command::new(env!("CARGO_BIN_EXE_manidext"))
        .args(["prep", "--config", cfg.to_str().unwrap(), "--dataset", "arctic", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(prep.status.success(), "{}", String::from_utf8_lossy(&prep.stderr));

    let (code, report) = verify(&["--data", out.to_str().unwrap()]);
    assert_eq!(code, Some(0));
    assert_eq!(report["passed"], true);
    let sequences = report["sequences"].as_array().unwrap();
    assert_eq!(sequences.len(), 3);
    for s in sequences {
        assert!(s["largest_m"].as_f64().unwrap() < 1e-6, "{s}");
        assert_eq!(s["hand_frames"].as_u64().unwrap(), 2 * s["frames"].as_u64().unwrap(), "{s}");
    }
    let truth = &report["ground_truth"][0];
    assert_eq!(truth["dataset"], "arctic");
    assert!(truth["v_contact"].as_f64().unwrap() > 0.9, "the sample's hands touch their objects: {truth}");

    // one raw object pose moved by 1 cm (ARCTIC's translations are in mm) in the middle
    let raw = dir.join("arctic");
    copy_dir(&sample_root(), &raw);
    let file = raw.join("raw_seqs/s01/box_use_01.object.npy");
    let bytes = std::fs::read(&file).unwrap();
    let frames = (bytes.len() - 10 - u16::from_le_bytes([bytes[8], bytes[9]]) as usize) / 28;
    nudge_object(&file, frames / 2, 4, 10.0);
    let (code, report) = verify(&["--data", out.to_str().unwrap(), "--input", raw.to_str().unwrap()]);
    assert_eq!(code, Some(4), "a failed check exits 4");
    assert_eq!(report["passed"], false);
    for s in report["sequences"].as_array().unwrap() {
        let largest = s["largest_m"].as_f64().unwrap();
        if s["id"] == "arctic/s01/box_use_01" {
            assert!((largest - 0.01).abs() < 1e-4, "the hands move by the object's 1 cm: {s}");
        } else {
            assert!(largest < 1e-6, "{s}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
