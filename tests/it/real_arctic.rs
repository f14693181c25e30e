//! The real-data checks (scripts/arctic_real_check.sh) on three real ARCTIC sequences, when
//! `../shared/data` holds ARCTIC and MANO (skipped with a line otherwise): a grab, a retake of a
//! use with the articulated part opened, and a use of the test subject. The stored hands must pose
//! to the raw hands within 1e-6 m, and the ground truth's own metrics are reported: real
//! captures are not penetration-free, so only their ranges are asserted.

use crate::common;
use std::process::Command;

#[test]
fn the_real_data_checks_pass_on_three_real_arctic_sequences() {
    let (Some(arctic), Some(mano)) = (common::real_data("arctic"), common::real_data("mano")) else { return };
    let work = std::env::temp_dir().join(format!("manidext-real-check-{}", std::process::id()));
    // the real config with a short embedding optimisation (the check is of prep, not of it)
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    let text = std::fs::read_to_string(common::repo().join("data/configs/arctic_real.toml")).unwrap();
    assert!(text.contains("steps = 10000"));
    let config = work.with_extension("toml");
    std::fs::write(&config, text.replace("steps = 10000", "steps = 150")).unwrap();
    let out = Command::new(common::repo().join("scripts/arctic_real_check.sh"))
        .args([arctic.to_str().unwrap(), mano.to_str().unwrap()])
        .args(["s01/box_grab_01", "s02/microwave_use_01_retake", "s09/laptop_use_01"])
        .env("BIN", env!("CARGO_BIN_EXE_manidext"))
        .env("WORK", &work)
        .env("CONFIG", &config)
        .output()
        .unwrap();
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("{said}");
    assert!(out.status.success(), "{said}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(work.join("verify.json")).unwrap()).unwrap();
    assert_eq!(report["passed"], true);
    let sequences = report["sequences"].as_array().unwrap();
    assert_eq!(sequences.len(), 3);
    for s in sequences {
        assert!(s["largest_m"].as_f64().unwrap() < 1e-6, "{s}");
        assert_eq!(s["hand_frames"].as_u64().unwrap(), 2 * s["frames"].as_u64().unwrap(), "ARCTIC has both hands: {s}");
        assert!(s["frames"].as_u64().unwrap() > 100, "{s}");
    }
    let truth = &report["ground_truth"][0];
    assert_eq!(truth["dataset"], "arctic");
    let pen = truth["pen_cm3"].as_f64().unwrap();
    let rate = truth["penetration_rate"].as_f64().unwrap();
    let contact = truth["v_contact"].as_f64().unwrap();
    assert!(pen.is_finite() && pen >= 0.0 && (0.0..=1.0).contains(&rate) && (0.0..=1.0).contains(&contact), "{truth}");
    eprintln!(
        "real ARCTIC ground truth on 3 sequences: Pen {pen:.3} cm3, penetration rate {rate:.4}, V-Contact {contact:.3}"
    );
    let _ = std::fs::remove_dir_all(&work);
    let _ = std::fs::remove_file(&config);
}

/// Every file of a prep output, by path below `out`, with its bytes.
fn files_of(out: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut files = std::collections::BTreeMap::new();
    let mut stack = vec![out.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                files.insert(p.strip_prefix(out).unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap());
            }
        }
    }
    files
}

/// Prep output is the same bytes on real data: three real ARCTIC sequences (a grab, a retake
/// with the articulated part opened, a use of the test subject) prepped with the real MANO at
/// 1 and at 2 threads, each from scratch (the hand embedding computed each time), give the
/// same bytes in every file; `manifest.json` differs only where it records the output folder
/// and the thread count (the resume journal is left out: it is not output).
#[test]
fn prep_of_real_arctic_is_the_same_bytes_at_one_and_two_threads() {
    let (Some(arctic), Some(mano)) = (common::real_data("arctic"), common::real_data("mano")) else { return };
    let work = std::env::temp_dir().join(format!("manidext-real-bytes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    let root =
        common::arctic_subset(&arctic, &["s01/box_grab_01", "s02/microwave_use_01_retake", "s09/laptop_use_01"], &work);
    let text = std::fs::read_to_string(common::repo().join("data/configs/arctic_real.toml")).unwrap();
    assert!(text.contains("steps = 10000"));
    let config = work.join("prep.toml");
    std::fs::write(&config, text.replace("steps = 10000", "steps = 150")).unwrap();
    let prep = |jobs: &str, out: &str| {
        let out = work.join(out);
        let result = Command::new(env!("CARGO_BIN_EXE_manidext"))
            .args(["prep", "--config", config.to_str().unwrap(), "--input", root.to_str().unwrap()])
            .args(["--hand-model", mano.to_str().unwrap(), "--jobs", jobs, "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
        out
    };
    let (one, two) = (prep("1", "one"), prep("2", "two"));
    let (mut a, mut b) = (files_of(&one), files_of(&two));
    // the resume record, not output: it records where the run staged its work
    a.remove(".prep-journal.json");
    b.remove(".prep-journal.json");
    let manifest = |files: &mut std::collections::BTreeMap<String, Vec<u8>>| -> serde_json::Value {
        let mut m: serde_json::Value = serde_json::from_slice(&files.remove("manifest.json").unwrap()).unwrap();
        let config = m["config"].as_object_mut().unwrap();
        // the two things the runs were told differently
        assert!(config.remove("out").is_some() && config.remove("jobs").is_some(), "{config:?}");
        m
    };
    let (ma, mb) = (manifest(&mut a), manifest(&mut b));
    assert_eq!(ma["sequences"].as_u64(), Some(3), "the three sequences kept");
    assert!(a.contains_key("sequences.parquet") && a.keys().any(|k| k.starts_with("frames/")), "{:?}", a.keys());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>(), "the same files");
    for (name, bytes) in &a {
        assert!(bytes == &b[name], "{name}: the bytes differ between --jobs 1 and --jobs 2");
    }
    assert_eq!(ma, mb, "the manifests, but for the output folder and the thread count");
    let _ = std::fs::remove_dir_all(&work);
}
