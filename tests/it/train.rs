//! `manidext train stage1` end to end: a prep of the sample, then a few steps at one and at
//! two threads; the loss columns of `metrics.parquet` are bitwise the same, and `manidext
//! sql --data RUN` reads them; then two steps of `manidext train stage2` at two threads and
//! at one (the same losses and weights), `manidext sample`
//! and `manidext eval` of both runs, and SQL over the generated and the real frames.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn manidext(args: &[&str], threads: &str) -> std::process::Output {
    let out =
        Command::new(env!("CARGO_BIN_EXE_manidext")).args(args).env("RAYON_NUM_THREADS", threads).output().unwrap();
    eprintln!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

fn losses(run: &Path) -> String {
    let out = manidext(
        &[
            "sql",
            "--data",
            run.to_str().unwrap(),
            "--format",
            "csv",
            "SELECT step, loss, loss_contact, loss_embedding, validation_loss, gradient_norm FROM metrics ORDER BY step",
        ],
        "2",
    );
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn stage1_trains_from_a_prep_output_with_the_same_losses_at_one_and_two_threads() {
    let dir = std::env::temp_dir().join(format!("manidext-train-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    let prep = manidext(
        &[
            "prep",
            "--config",
            repo().join("data/configs/check.toml").to_str().unwrap(),
            "--out",
            data.to_str().unwrap(),
        ],
        "2",
    );
    assert!(prep.status.success());
    // the sample's stage-1 config, shortened
    let text = std::fs::read_to_string(repo().join("data/configs/stage1.toml")).unwrap();
    let text = text
        .replace("steps = 100", "steps = 4")
        .replace("checkpoint_every = 50", "checkpoint_every = 2")
        .replace("validate_every = 25", "validate_every = 2");
    let config = dir.join("stage1.toml");
    std::fs::write(&config, text).unwrap();
    let mut tables = Vec::new();
    for threads in ["1", "2"] {
        let run = dir.join(format!("run-{threads}"));
        let out = manidext(
            &[
                "train",
                "stage1",
                "--config",
                config.to_str().unwrap(),
                "--data",
                data.to_str().unwrap(),
                "--run",
                run.to_str().unwrap(),
            ],
            threads,
        );
        assert!(out.status.success());
        assert!(String::from_utf8_lossy(&out.stdout).contains("finished at step 4"));
        for file in ["run.json", "metrics.parquet", "checkpoints/step-0000004/model.safetensors"] {
            assert!(run.join(file).is_file(), "{file}");
        }
        tables.push(losses(&run));
    }
    assert_eq!(tables[0].lines().filter(|l| !l.is_empty()).count(), 5, "a header and four steps: {}", tables[0]);
    assert_eq!(tables[0], tables[1]);
    // `train metrics` (no DataFusion) prints the values DataFusion reads from metrics.parquet
    let printed = manidext(&["train", "metrics", "--run", dir.join("run-1").to_str().unwrap()], "2");
    assert!(printed.status.success());
    let printed = String::from_utf8(printed.stdout).unwrap();
    let header: Vec<&str> = printed.lines().next().unwrap().split(',').collect();
    let columns = ["step", "loss", "loss_contact", "loss_embedding", "validation_loss", "gradient_norm"];
    let at: Vec<usize> = columns.iter().map(|c| header.iter().position(|h| h == c).expect(c)).collect();
    let parse = |line: &str, picks: &[usize]| -> Vec<Option<u32>> {
        let cells: Vec<&str> = line.split(',').collect();
        picks.iter().map(|&i| cells[i].parse::<f32>().ok().map(f32::to_bits)).collect()
    };
    let ours: Vec<_> = printed.lines().skip(1).map(|l| parse(l, &at)).collect();
    let theirs: Vec<_> =
        tables[0].lines().skip(1).filter(|l| !l.is_empty()).map(|l| parse(l, &[0, 1, 2, 3, 4, 5])).collect();
    assert_eq!(ours, theirs, "train metrics:\n{printed}\nsql:\n{}", tables[0]);
    // the same weights are the same bytes in every process (burn's metadata map and random
    // parameter ids are kept out of model.safetensors), so its sha256 names the weights
    let weights = |threads: &str| {
        std::fs::read(dir.join(format!("run-{threads}/checkpoints/step-0000004/model.safetensors"))).unwrap()
    };
    assert!(weights("1") == weights("2"), "model.safetensors differs between two runs of the same training");
    // stage 2 with its sample config (ManiDext, tiny), two steps, at two threads and at one:
    // its penetration search runs per hand on rayon, and its losses and weights are the same
    let stage2 = |threads: &str| -> (PathBuf, String) {
        let run = dir.join(format!("run-stage2-{threads}"));
        let out = manidext(
            &["train", "stage2", "--data", data.to_str().unwrap(), "--run", run.to_str().unwrap(), "--steps", "2"],
            threads,
        );
        assert!(out.status.success());
        assert!(String::from_utf8_lossy(&out.stdout).contains("stage 2 finished at step 2"));
        let sql = manidext(
            &[
                "sql",
                "--data",
                run.to_str().unwrap(),
                "--format",
                "csv",
                "SELECT step, loss_data, loss_joints, loss_velocity, loss_attraction, loss_consistency, loss_penetration, gradient_norm FROM metrics ORDER BY step",
            ],
            "2",
        );
        assert!(sql.status.success());
        (run, String::from_utf8(sql.stdout).unwrap())
    };
    let (run, losses2) = stage2("2");
    let (run_one, losses1) = stage2("1");
    assert_eq!(losses2, losses1, "stage 2's losses at two threads and at one");
    let weights2 = std::fs::read(run.join("checkpoints/step-0000002/model.safetensors")).unwrap();
    assert!(weights2 == std::fs::read(run_one.join("checkpoints/step-0000002/model.safetensors")).unwrap());
    assert_eq!(losses2.lines().filter(|l| !l.is_empty()).count(), 3);
    let penetration: Vec<f64> = losses2
        .lines()
        .skip(1)
        .filter(|l| !l.is_empty())
        .map(|l| l.split(',').nth(6).unwrap().parse().unwrap())
        .collect();
    assert!(
        penetration[penetration.len() - 1] > 0.0,
        "the compared steps include the penetration search: {penetration:?}"
    );
    // sample both stages (4 respaced steps, two samples) and evaluate
    let generated = dir.join("generated");
    let run1 = dir.join("run-1");
    let sample_args = [
        "sample",
        "--stage1",
        run1.to_str().unwrap(),
        "--stage2",
        run.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--steps",
        "4",
        "--samples",
        "2",
        "--out",
        generated.to_str().unwrap(),
    ];
    let out = manidext(&sample_args, "2");
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("frames/s"));
    assert!(generated.join("generated.json").is_file());
    // again: every shard is kept
    let out = manidext(&sample_args, "2");
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("already in"));
    let out = manidext(&["eval", "--generated", generated.to_str().unwrap()], "2");
    assert!(out.status.success());
    let table = String::from_utf8_lossy(&out.stdout).into_owned();
    for word in ["ground truth", "generated", "Pen cm3", "V-Contact", "V-MPVPE", "arctic", "grab", "hoi4d"] {
        assert!(table.contains(word), "{word}: {table}");
    }
    // generated and real data side by side in SQL
    let sql = manidext(
        &[
            "sql",
            "--data",
            generated.to_str().unwrap(),
            "--format",
            "csv",
            "SELECT g.sample, count(*) AS n FROM generated g JOIN frames f USING (sequence_id, frame) \
             JOIN eval e ON e.sequence_id = g.sequence_id AND e.sample = g.sample GROUP BY g.sample ORDER BY g.sample",
        ],
        "2",
    );
    assert!(sql.status.success());
    let text = String::from_utf8_lossy(&sql.stdout).into_owned();
    let rows: Vec<&str> = text.lines().filter(|l| !l.is_empty()).collect();
    assert_eq!(rows.len(), 3, "a header and samples 0 and 1: {text}");
    // a trajectory file: the first frames of a test sequence's object motion
    let trajectory = dir.join("lift.txt");
    std::fs::write(
        &trajectory,
        "object = arctic/box\nhands = right\n1 0 0 0 1 0 0 0 1 0 0 0.5 0\n1 0 0 0 1 0 0 0 1 0 0.01 0.5 0.1\n",
    )
    .unwrap();
    let out = manidext(
        &[
            "sample",
            "--stage1",
            run1.to_str().unwrap(),
            "--stage2",
            run.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--steps",
            "3",
            "--trajectory",
            trajectory.to_str().unwrap(),
            "--out",
            dir.join("from-file").to_str().unwrap(),
        ],
        "2",
    );
    assert!(out.status.success());
    // several files in one call; two that give one sequence id are refused, naming both
    let twin = dir.join("again").join(trajectory.file_name().unwrap());
    std::fs::create_dir_all(twin.parent().unwrap()).unwrap();
    std::fs::copy(&trajectory, &twin).unwrap();
    let (d1, d2, r1, r2) = (data.to_str().unwrap(), dir.join("twins"), run1.to_str().unwrap(), run.to_str().unwrap());
    let args = ["sample", "--stage1", r1, "--stage2", r2, "--data", d1, "--steps", "3", "--out", d2.to_str().unwrap()];
    let out =
        manidext(&[&args[..], &["--trajectory", trajectory.to_str().unwrap(), twin.to_str().unwrap()]].concat(), "2");
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && text.contains("both give the sequence id"), "{text}");
    assert!(text.contains(trajectory.to_str().unwrap()) && text.contains(twin.to_str().unwrap()), "{text}");
    // view: a generated sequence beside the data's (MCAP and a still), then the
    // trajectory's (no ground truth; the object points computed as prep computes them)
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(generated.join("generated.json")).unwrap()).unwrap();
    let id = manifest["sequences"][0]["id"].as_str().unwrap().to_owned();
    let mcap = dir.join("views/one.mcap");
    let png = dir.join("views/one.png");
    let out = manidext(
        &[
            "view",
            "--generated",
            generated.to_str().unwrap(),
            "--sequence",
            &id,
            "--sample",
            "1",
            "--out",
            mcap.to_str().unwrap(),
            "--png",
            png.to_str().unwrap(),
        ],
        "2",
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(text.contains("bytes/frame") && text.contains("frames/s written") && text.contains("drawn to"), "{text}");
    assert!(std::fs::read(&mcap).unwrap().starts_with(b"\x89MCAP0\r\n"));
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG\r\n"));
    let from_file: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("from-file/generated.json")).unwrap()).unwrap();
    let id = from_file["sequences"][0]["id"].as_str().unwrap().to_owned();
    let out = manidext(
        &[
            "view",
            "--generated",
            dir.join("from-file").to_str().unwrap(),
            "--sequence",
            &id,
            "--out",
            dir.join("views/trajectory.mcap").to_str().unwrap(),
        ],
        "2",
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("2 frames"));
    // an unknown sequence: near matches, a failure status
    let out = manidext(
        &[
            "view",
            "--data",
            data.to_str().unwrap(),
            "--sequence",
            "arctic/s10/box_grab_1",
            "--out",
            mcap.to_str().unwrap(),
        ],
        "2",
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("did you mean arctic/s10/box_grab_01"));
    // without a prep output: a clear error
    let out = manidext(&["train", "stage1", "--data", dir.join("nothing").to_str().unwrap()], "2");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a prep output"));
    let _ = std::fs::remove_dir_all(&dir);
}
