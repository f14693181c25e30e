//! End-to-end tests of the `manidext` binary.

use std::path::PathBuf;
use std::process::Command;

fn manidext() -> Command {
    Command::new(env!("CARGO_BIN_EXE_manidext"))
}

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("pipeline/tests/fixtures").join(rel)
}

#[test]
fn help_lists_the_planned_subcommands() {
    let out = manidext().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for sub in ["prep", "embed", "sql", "stats", "train", "sample", "eval", "view", "inspect"] {
        assert!(text.contains(sub), "--help lacks {sub}:\n{text}");
    }
}

#[test]
fn view_without_a_sequence_says_what_it_needs() {
    let out = manidext().arg("view").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sequence"));
}

#[test]
fn train_without_a_stage_names_both() {
    let out = manidext().arg("train").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("stage1") && text.contains("stage2"), "{text}");
}

#[test]
fn inspect_prints_structure_and_selects_paths() {
    let out =
        manidext().arg("inspect").arg(fixture("npy/object_dict.npy")).args(["--path", "right.pose"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("right.pose: ndarray float32 (4, 45) [0.25, 0.25"), "{text}");

    let out =
        manidext().arg("inspect").arg(fixture("npy/object_dict.npy")).args(["--path", "right.nope"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("right: no key \"nope\" (has rot, pose, trans, shape, fitting_err)"), "{err}");
    assert_eq!(err.matches("no key").count(), 1, "the message is printed once: {err}");
}
