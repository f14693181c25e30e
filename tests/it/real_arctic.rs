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
