//! Tab. 3's World Coord: data prepped with `frame = "world"` trains both stages, samples and
//! is evaluated through the same code as object-frame data; moved into the object frame,
//! its hands are the object-frame prep's hands, and the penetration term and the metrics of
//! the data's own hands agree with the object frame's; a run refuses data of the other
//! frame, naming both.

use crate::common;

use burn::tensor::Tensor;
use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use pipeline::stages::canon::Frame;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use train::data::PrepData;
use train::eval::{EvalOptions, Hands, pose_columns};
use train::learn::stage2::{self, Stage2};
use train::run::{Stage, TrainConfig, hand_model_of};

use train::sample::{SampleOptions, Sampler, SequenceInput};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-train-frame-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// GRAB (both hands, personalised templates) and HOI4D (one hand, an articulated object)
/// of the sample, in `frame`, once per test binary: (folder, data).
fn prepped(frame: Frame) -> (PathBuf, Arc<PrepData>) {
    static DIRS: OnceLock<[PathBuf; 2]> = OnceLock::new();
    let dirs = DIRS.get_or_init(|| {
        let base = temp("data");
        Frame::ALL.map(|frame| {
            let out = base.join(frame.name());
            let config_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs/check.toml");
            let mut config = PrepConfig::load(&config_path).unwrap();
            config.datasets.retain(|d| d.name != "arctic");
            config.frame = frame;
            config.out = out.clone();
            job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap();
            out
        })
    });
    let dir = dirs[usize::from(frame == Frame::World)].clone();
    let data = Arc::new(PrepData::open(&dir).unwrap());
    (dir, data)
}

fn train(stage: u8, data: &Path, run: &Path, resume: bool) -> Result<(), train::run::RunError> {
    common::train_tiny(stage, data, run, resume)
}

fn device() -> burn::tensor::Device {
    train::learn::device::open("flex").unwrap().autodiff()
}

fn values(t: Tensor<1>) -> f64 {
    f64::from(t.into_data().try_to_vec::<f32>().unwrap()[0])
}

#[test]
fn world_hands_in_the_object_frame_are_the_object_preps_hands_and_the_penetration_term_agrees() {
    let _device = common::device_lock();
    let (_, world) = prepped(Frame::World);
    let (_, object) = prepped(Frame::Object);
    assert_eq!((world.identity.frame, object.identity.frame), (Frame::World, Frame::Object));
    let ids = |d: &PrepData| d.sequences.iter().map(|s| (s.id.clone(), s.frames)).collect::<Vec<_>>();
    assert_eq!(ids(&world), ids(&object), "the same clips in either frame");
    let flex = train::learn::device::open("flex").unwrap();
    let models = hand_model_of(&world, &TrainConfig::default()).unwrap();
    let hands = Hands::new(&models, &flex).unwrap();
    let mut worst = 0.0f64;
    let mut moved = 0.0f64;
    for (index, entry) in world.sequences.iter().enumerate() {
        let w = SequenceInput::from_data(&world, index).unwrap();
        let o = SequenceInput::from_data(&object, index).unwrap();
        let templates: [Option<&[f32]>; 2] =
            [0, 1].map(|h| entry.hand_template[h].as_ref().map(|id| world.templates[id].as_slice()));
        let pw = pose_columns(&hands, &w.columns, templates, Frame::World);
        let po = pose_columns(&hands, &o.columns, templates, Frame::Object);
        let raw_world = pose_columns(&hands, &w.columns, templates, Frame::Object);
        for h in 0..2 {
            for f in 0..w.frames {
                assert_eq!(pw[h][f].is_some(), po[h][f].is_some(), "{}: frame {f} hand {h}", entry.id);
                let (Some(a), Some(b), Some(r)) = (&pw[h][f], &po[h][f], &raw_world[h][f]) else { continue };
                for ((x, y), z) in a.iter().zip(b).zip(r) {
                    worst = worst.max((0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0, f64::max));
                    moved = moved.max((0..3).map(|k| (z[k] - y[k]).abs()).fold(0.0, f64::max));
                }
            }
        }
    }
    assert!(worst < 2e-5, "world hands moved into the object frame vs the object prep's: {worst:.2e} m");
    assert!(moved > 0.05, "the sample's world and object frames differ (by {moved:.3} m), or the check is empty");

    // stage 2's penetration term of the data's own hands: the object posed into the world
    // against world hands = the object in its frame against object-frame hands
    let device = train::learn::device::open("flex").unwrap();
    let open = |d: &PrepData| Stage2::open(d, &TrainConfig::default(), &device).unwrap();
    let (sw, so) = (open(&world), open(&object));
    let mut touching = 0;
    for entry in &world.sequences {
        let prefix = entry.id.as_str();
        let ww = common::windows_of(&world, &[(prefix, 0)], 120, &stage2::COLUMNS);
        let wo = common::windows_of(&object, &[(prefix, 0)], 120, &stage2::COLUMNS);
        let bw = sw.batch(&ww, &stage2::contexts(&world, &ww), &device);
        let bo = so.batch(&wo, &stage2::contexts(&object, &wo), &device);
        assert!(bw.surface.iter().flatten().all(|s| s.pose.is_some()), "world frames pose their surface");
        assert!(bo.surface.iter().flatten().all(|s| s.pose.is_none()));
        let pen = |s: &Stage2, b: &stage2::Stage2Batch| values(s.loss(b.z.clone(), b, true).terms[5].clone());
        let (a, b) = (pen(&sw, &bw), pen(&so, &bo));
        eprintln!("{prefix}: penetration {a} (world) vs {b} (object frame)");
        assert!((a - b).abs() <= 1e-2 * b + 1e-7, "{prefix}: penetration {a} (world) vs {b} (object frame)");
        touching += usize::from(b > 0.0);
    }
    assert!(touching > 0, "some of the data's own hands reach inside the object (else the check is empty)");
}

#[test]
fn world_psi_is_the_bps_then_the_pose_and_a_trajectory_file_gives_prep_s_world_bps() {
    let _device = common::device_lock();
    use nalgebra::Matrix3;
    use schemas::tables::frames;
    let (_, world) = prepped(Frame::World);
    let index = world.sequences.iter().position(|s| s.id.starts_with("hoi4d/")).unwrap();
    let input = SequenceInput::from_data(&world, index).unwrap();
    let ww = common::windows_of(&world, &[("hoi4d/", 0)], 8, &train::learn::stage1::COLUMNS);
    let (r, d, a, bps) = (
        input.floats(frames::OBJECT_ROTATION),
        input.floats(frames::OBJECT_TRANSLATION),
        input.floats(frames::ARTICULATION),
        input.floats(frames::BPS),
    );
    for l in 0..8 {
        let mut psi = Vec::new();
        train::learn::stage1::push_condition(&ww[0], l, Frame::World, &mut psi);
        assert_eq!(psi.len(), train::learn::stage1::CONDITION);
        assert_eq!(&psi[..1536], &bps[l * 1536..(l + 1) * 1536]);
        let rotation = Matrix3::from_fn(|i, j| f64::from(r[l * 9 + 3 * i + j]));
        let six = pipeline::geometry::rotation::encode(&rotation).map(|x| x as f32);
        assert_eq!(&psi[1536..1542], &six, "frame {l}: 6D of R_l (its first two columns)");
        assert_eq!(&psi[1542..1545], &d[l * 3..l * 3 + 3], "frame {l}: D_l");
        assert_eq!(psi[1545], a[l], "frame {l}: a_l");
    }
    // a trajectory file of the sequence's poses: the world BPS prep stored
    let dir = temp("trajectory");
    std::fs::create_dir_all(&dir).unwrap();
    let text = common::trajectory_of(&input);
    let file = dir.join("motion.txt");
    std::fs::write(&file, text).unwrap();
    let read = train::sample::trajectory::read(&file, &world).unwrap();
    for (name, tolerance) in [(frames::BPS_CENTER, 1e-5), (frames::BPS, 1e-4)] {
        let worst = read.floats(name).iter().zip(input.floats(name)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(worst < tolerance, "{name}: {worst}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn world_data_trains_both_stages_samples_evaluates_and_a_run_refuses_the_other_frame() {
    let _device = common::device_lock();
    let base = temp("train");
    let ((wd, world), (od, object)) = (prepped(Frame::World), prepped(Frame::Object));
    let mut truth_rows = Vec::new();
    for (frame, data_dir, data) in [(Frame::World, &wd, &world), (Frame::Object, &od, &object)] {
        let (r1, r2) = (base.join(format!("{frame}-stage1")), base.join(format!("{frame}-stage2")));
        train(1, data_dir, &r1, false).unwrap();
        train(2, data_dir, &r2, false).unwrap();
        let record: serde_json::Value = serde_json::from_slice(&std::fs::read(r2.join("run.json")).unwrap()).unwrap();
        assert_eq!(record["data"]["frame"], frame.name());
        let options = SampleOptions {
            steps: None,
            samples: 1,
            seed: 3,
            overlap: None,
            gt_contact: false,
            update: Default::default(),
            batch: 1,
        };
        let sampler = Sampler::open(&r1, &r2, data, &device(), options).unwrap();
        let inputs: Vec<SequenceInput> = (0..data.sequences.len())
            .filter(|&i| data.sequences[i].split == "test")
            .map(|i| SequenceInput::from_data(data, i).unwrap())
            .collect();
        assert!(!inputs.is_empty());
        let generated = base.join(format!("{frame}-generated"));
        train::sample::generate(&sampler, data, &inputs, &generated, &mut |_| {}).unwrap();
        let flex = train::learn::device::open("flex").unwrap();
        let (_, rows) =
            train::eval::evaluate(&generated, data, &flex, &EvalOptions::default(), &mut |_, _, _| {}).unwrap();
        for r in rows.iter().filter(|r| r.method == "generated") {
            assert!(r.score.frames > 0 && r.score.pen().is_some_and(f64::is_finite), "{frame}: {}", r.sequence_id);
        }
        truth_rows.push(rows.into_iter().filter(|r| r.method == "ground truth").collect::<Vec<_>>());
    }
    // the data's own hands score the same in either frame (eval moves world hands into the
    // object frame); Pen is voxelised, so within a voxel's worth of rounding
    let (w, o) = (&truth_rows[0], &truth_rows[1]);
    assert_eq!(w.len(), o.len());
    for (a, b) in w.iter().zip(o) {
        assert_eq!(a.sequence_id, b.sequence_id);
        let (sa, sb) = (&a.score, &b.score);
        let (pa, pb) = (sa.pen().unwrap(), sb.pen().unwrap());
        assert!((pa - pb).abs() <= 0.02 * pb.max(0.1), "{}: Pen {pa} vs {pb}", a.sequence_id);
        assert!((sa.penetration_rate().unwrap() - sb.penetration_rate().unwrap()).abs() < 1e-3, "{}", a.sequence_id);
        assert_eq!(sa.v_contact().is_some(), sb.v_contact().is_some());
        if let (Some(x), Some(y)) = (sa.v_contact(), sb.v_contact()) {
            assert!((x - y).abs() < 0.02, "{}: V-Contact {x} vs {y}", a.sequence_id);
        }
    }
    // a world run refuses object-frame data, naming both frames; and so does its resume
    let options = SampleOptions {
        steps: None,
        samples: 1,
        seed: 0,
        overlap: None,
        gt_contact: false,
        update: Default::default(),
        batch: 1,
    };
    let text = Sampler::open(&base.join("world-stage1"), &base.join("world-stage2"), &object, &device(), options)
        .err()
        .unwrap()
        .to_string();
    assert!(text.contains("frame") && text.contains("world") && text.contains("object"), "{text}");
    let text = train(1, &od, &base.join("world-stage1"), true).unwrap_err().to_string();
    assert!(text.contains("frame") && text.contains("world") && text.contains("object"), "{text}");
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn view_shows_world_data_in_the_object_frame_as_it_shows_object_data() {
    let _device = common::device_lock();
    use train::view::{ViewOptions, load_scene};
    let ((_, world), (_, object)) = (prepped(Frame::World), prepped(Frame::Object));
    let id = world.sequences.iter().find(|s| s.id.starts_with("grab/s1/")).unwrap().id.clone();
    let options = ViewOptions { sequence: id.clone(), ..ViewOptions::default() };
    let (sw, so) = (load_scene(&world, &options).unwrap(), load_scene(&object, &options).unwrap());
    assert_eq!(sw.metadata["data_frame"], "world");
    let (tw, to) = (sw.truth.as_ref().unwrap(), so.truth.as_ref().unwrap());
    let mut worst = 0.0f64;
    for s in 0..2 {
        for (a, b) in tw.vertices[s].iter().zip(&to.vertices[s]).chain(tw.joints[s].iter().zip(&to.joints[s])) {
            assert_eq!(a.is_some(), b.is_some());
            let (Some(a), Some(b)) = (a, b) else { continue };
            for (x, y) in a.iter().zip(b) {
                worst = worst.max((0..3).map(|k| (x[k] - y[k]).abs()).fold(0.0, f64::max));
            }
        }
    }
    assert!(worst < 2e-5, "{id}: hands of the world scene vs the object scene: {worst:.2e} m");
    // the world data's object points, moved into the object frame, lie on the object there
    let mut off = 0.0f64;
    for f in 0..sw.frames {
        let vertices = sw.object_vertices(f);
        for p in &sw.points[f * 512..(f + 1) * 512] {
            let d =
                vertices.iter().map(|v| (0..3).map(|k| (v[k] - p[k]).powi(2)).sum::<f64>()).fold(f64::MAX, f64::min);
            off = off.max(d.sqrt());
        }
    }
    assert!(off < 1e-5, "{id}: object points {off:.2e} m off the object");
}
