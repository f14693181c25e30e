//! The GRAB and HOI4D (CAMS) sources on the embedded sample: what they load reproduces
//! the positions data/make_sample.py recorded with numpy, the resampling keeps the right
//! frames, HOI4D's articulation is recovered from its two rigid parts, and broken files
//! (data/make_bad_sources.py) give errors naming the file and the field.

use crate::common;

use common::{assert_close, data, f64s, sample_facts as facts, sample_hands as hands};
use nalgebra::Vector3;
use pipeline::datasets::grab::{self, Grab, GrabOptions, Split};
use pipeline::datasets::hoi4d::{self, Hoi4d, Hoi4dOptions};
use pipeline::datasets::{Articulation, RawSequence};
use pipeline::hand::{ForwardOptions, HandModels};
use serde_json::Value as Json;

fn grab_options(fps: f64) -> GrabOptions {
    GrabOptions { split: Split::Subjects(vec!["s10".into()]), fps, pose_tolerance: 1e-4, allow_mean_shape: false }
}

fn hoi4d_options() -> Hoi4dOptions {
    Hoi4dOptions {
        source_fps: hoi4d::SOURCE_FPS,
        use_lists: true,
        test_instances: vec!["pliers/N11".into()],
        fps: None,
        articulation_tolerance: 1e-3,
        categories: None,
    }
}

fn check(got: &[[f64; 3]], want: &Json, what: &str) {
    for (id, v) in want.as_object().unwrap() {
        let i: usize = id.parse().unwrap();
        assert_close(&got[i], &f64s(v), 1e-5, &format!("{what} vertex {i}"));
    }
}

/// Hand vertices and joints of frame `i` of a loaded sequence, with its own models.
fn posed_hand(raw: &RawSequence, hands: &HandModels, h: usize, i: usize) -> pipeline::hand::HandOutput {
    let model = raw.models[h].as_deref().unwrap_or(if h == 0 { &hands.left } else { &hands.right });
    model.forward(&raw.hands[h][i], &ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }).unwrap()
}

/// Object vertices of frame `i` in the world.
fn posed_object(raw: &RawSequence, i: usize) -> Vec<[f64; 3]> {
    let pose = &raw.object_poses[i];
    let local = raw.object.posed(&raw.articulation.parts(pose.articulation));
    local.iter().map(|v| (pose.rotation * Vector3::from(*v) + pose.translation).into()).collect()
}

#[test]
fn grab_sequences_load_resampled_and_match_the_recorded_positions() {
    let hands = hands();
    let facts = facts();
    let source = Grab::open(&data("sample/grab"), grab_options(30.0)).unwrap();
    assert_eq!(source.sequences().len(), 3);
    for seq in facts["grab"].as_array().unwrap() {
        let file = seq["file"].as_str().unwrap();
        let id = format!("grab/{}", file.trim_start_matches("grab/").trim_end_matches(".npz"));
        let info = source.sequences().iter().find(|s| s.id == id).unwrap_or_else(|| panic!("{id} discovered"));
        assert_eq!(info.object, seq["object"].as_str().unwrap());
        assert_eq!(info.split, if seq["subject"] == "s10" { "test" } else { "train" });
        assert_eq!(info.action, seq["intent"].as_str().unwrap().split('_').next().unwrap());
        let raw = source.load(info, &hands).unwrap();
        let frames = seq["frames"].as_u64().unwrap() as usize;
        // 120 → 30 fps: every fourth frame from the first
        assert_eq!((raw.fps, raw.info.source_fps), (30.0, 120.0));
        assert_eq!(raw.frames(), frames.div_ceil(4));
        assert_eq!(raw.source_frame_count as usize, frames);
        assert!(raw.source_frames.iter().enumerate().all(|(i, &k)| k as usize == 4 * i));
        // the shape: personalised templates; betas where they ship (s1), zero otherwise
        let with_betas = seq["betas_file"].as_bool().unwrap();
        assert_eq!(raw.shape_source, if with_betas { "vtemp+betas_file" } else { "vtemp" });
        for h in 0..2 {
            let model = raw.models[h].as_deref().expect("personalised template");
            // the template holds the shape: the hands are posed with zero betas
            assert!(raw.hands[h].iter().all(|p| p.betas.iter().all(|&b| b == 0.0)));
            if with_betas {
                let betas = raw.recorded_betas[h].as_ref().expect("the betas file is kept for reference");
                let shared = if h == 0 { &hands.left } else { &hands.right };
                for (a, b) in shared.blend_shapes(betas).unwrap().iter().zip(&model.v_template) {
                    assert_close(a, b, 1e-6, "recorded betas shape the template into vtemp");
                }
            } else {
                assert!(raw.recorded_betas[h].is_none());
            }
        }
        let mut checked = 0;
        for (frame, want) in seq["check"].as_object().unwrap() {
            let k: usize = frame.parse().unwrap();
            if !k.is_multiple_of(4) {
                continue; // not a kept frame at 30 fps
            }
            let i = k / 4;
            for (h, side) in [(0, "left"), (1, "right")] {
                let out = posed_hand(&raw, &hands, h, i);
                check(&out.vertices, &want[side]["vertices"], &format!("{id} frame {k} {side}"));
            }
            check(&posed_object(&raw, i), &want["object"], &format!("{id} frame {k} object"));
            checked += 1;
        }
        assert!(checked >= 2, "{id}: frames 0 and T/2 are kept");
        // the dataset's labels, at the source rate, are the frames the script labelled
        let full = Grab::open(&data("sample/grab"), grab_options(120.0)).unwrap().load(info, &hands).unwrap();
        let labelled = full.dataset_contact.as_ref().unwrap().iter().filter(|&&c| c).count();
        assert_eq!(labelled as u64, seq["labelled_contact_frames"].as_u64().unwrap(), "{id}");
        let kept = raw.dataset_contact.as_ref().unwrap();
        assert!(kept.iter().enumerate().all(|(i, &c)| c == full.dataset_contact.as_ref().unwrap()[4 * i]));
    }
}

#[test]
fn grab_rates_that_do_not_divide_the_source_rate_are_refused() {
    let hands = hands();
    let source = Grab::open(&data("sample/grab"), grab_options(50.0)).unwrap();
    let err = source.load(&source.sequences()[0], &hands).unwrap_err().to_string();
    assert!(err.contains("50 fps does not divide the source rate 120"), "{err}");
    assert!(err.contains(".npz"), "{err}");
}

#[test]
fn grab_object_split_uses_the_object_lists() {
    let default = Split::Objects {
        test: grab::OBJECT_SPLIT_TEST.iter().map(|s| s.to_string()).collect(),
        val: grab::OBJECT_SPLIT_VAL.iter().map(|s| s.to_string()).collect(),
    };
    let source = Grab::open(&data("sample/grab"), GrabOptions { split: default, ..grab_options(30.0) }).unwrap();
    // neither sample object is in GRAB's test or val list: all train, s10 included
    assert!(source.sequences().iter().all(|s| s.split == "train"));
    let custom = Split::Objects { test: vec!["cylindermedium".into()], val: vec!["cubesmall".into()] };
    let source = Grab::open(&data("sample/grab"), GrabOptions { split: custom, ..grab_options(30.0) }).unwrap();
    for s in source.sequences() {
        assert_eq!(s.split, if s.object == "cylindermedium" { "test" } else { "val" }, "{}", s.id);
    }
}

#[test]
fn hoi4d_sequences_recover_the_articulation_and_the_wrist() {
    let hands = hands();
    let facts = facts();
    let source = Hoi4d::open(&data("sample/hoi4d"), hoi4d_options()).unwrap();
    assert_eq!(source.categories(), ["pliers"]);
    for seq in facts["hoi4d"].as_array().unwrap() {
        let video = seq["video"].as_str().unwrap();
        let stem = video.trim_end_matches(".pt");
        let info = source.sequences().iter().find(|s| s.id.ends_with(stem)).unwrap();
        let instance = seq["instance"].as_str().unwrap();
        assert_eq!(info.object, format!("pliers_{instance}"));
        // the CAMS list files decide (N07 is listed as test)
        assert_eq!(info.split, if instance == "N07" { "test" } else { "train" }, "{video}");
        let raw = source.load(info, &hands).unwrap();
        assert_eq!(raw.present(), [false, true], "CAMS has the right hand only");
        assert_eq!(raw.frames() as u64, seq["frames"].as_u64().unwrap());
        // the hinge: z through the origin of the base part, angles as the script moved it
        let Articulation::Revolute { axis, pivot } = raw.articulation else { panic!("articulated") };
        assert_close(&axis, &f64s(&seq["hinge_axis_in_base"]), 1e-4, "hinge axis");
        assert_close(&pivot, &f64s(&seq["hinge_pivot_in_base"]), 1e-4, "hinge pivot");
        let angles: Vec<f64> = raw.object_poses.iter().map(|p| p.articulation).collect();
        assert_close(&angles, &f64s(&seq["articulation"]), 1e-4, &format!("{video} articulation"));
        assert!(raw.articulation_residual.unwrap() < 1e-4 && raw.pivot_residual.unwrap() < 1e-4);
        assert_eq!(raw.object.axis, Some(axis));
        assert_eq!(raw.object.pivot, Some(pivot));
        for (frame, want) in seq["check"].as_object().unwrap() {
            let k: usize = frame.parse().unwrap();
            let out = posed_hand(&raw, &hands, 1, k);
            // hand_trans is the wrist: MANO's transl was converted so that J0 lands on it
            assert_close(&out.joints[0], &f64s(&want["right"]["wrist"]), 1e-5, &format!("{video} frame {k} wrist"));
            check(&out.vertices, &want["right"]["vertices"], &format!("{video} frame {k} right"));
            check(&posed_object(&raw, k), &want["object"], &format!("{video} frame {k} object"));
        }
    }
    // resampled to half the rate: every second frame, angles unchanged
    let half =
        Hoi4d::open(&data("sample/hoi4d"), Hoi4dOptions { fps: Some(hoi4d::SOURCE_FPS / 2.0), ..hoi4d_options() })
            .unwrap();
    let seq = &facts["hoi4d"][0];
    let info = half.sequences().iter().find(|s| s.id.ends_with(seq["video"].as_str().unwrap().trim_end_matches(".pt")));
    let raw = half.load(info.unwrap(), &hands).unwrap();
    let recorded = f64s(&seq["articulation"]);
    assert_eq!(raw.frames(), recorded.len().div_ceil(2));
    for (i, p) in raw.object_poses.iter().enumerate() {
        assert_eq!(raw.source_frames[i] as usize, 2 * i);
        assert!((p.articulation - recorded[2 * i]).abs() < 1e-4);
    }
    // without the lists, the configured instances are test
    let options = Hoi4dOptions { use_lists: false, test_instances: vec!["pliers/N03".into()], ..hoi4d_options() };
    let source = Hoi4d::open(&data("sample/hoi4d"), options).unwrap();
    for s in source.sequences() {
        assert_eq!(s.split, if s.object == "pliers_N03" { "test" } else { "train" }, "{}", s.id);
    }
}

#[test]
fn hoi4d_categories_select_meta_files_and_a_missing_one_is_named() {
    let only = Hoi4dOptions { categories: Some(vec!["pliers".into()]), ..hoi4d_options() };
    let source = Hoi4d::open(&data("sample/hoi4d"), only).unwrap();
    assert_eq!(source.categories(), ["pliers"]);
    assert_eq!(source.sequences().len(), 3);
    let missing = Hoi4dOptions { categories: Some(vec!["pliers".into(), "scissors".into()]), ..hoi4d_options() };
    let text = Hoi4d::open(&data("sample/hoi4d"), missing).err().unwrap().to_string();
    assert!(text.contains("scissors_meta.torch") && text.contains("pliers"), "{text}");
}

#[test]
fn a_hinge_fit_reports_motion_that_is_not_one_rotation() {
    use nalgebra::Matrix3;
    let rot = |v: [f64; 3]| pipeline::hand::rodrigues(v);
    let rest = (Matrix3::identity(), Vector3::zeros());
    // rotation about x through (0, 0.1, 0): fitted exactly
    let c = Vector3::new(0.0, 0.1, 0.0);
    let about_x: Vec<_> = (0..20)
        .map(|k| {
            let r = rot([0.05 * k as f64, 0.0, 0.0]);
            (r, c - r * c)
        })
        .collect();
    let fit = hoi4d::fit_hinge(&about_x, rest);
    assert_close(&fit.hinge.axis, &[1.0, 0.0, 0.0], 1e-9, "axis");
    assert_close(&fit.hinge.pivot, &[0.0, 0.1, 0.0], 1e-9, "pivot");
    assert!(fit.rotation_residual < 1e-9 && fit.translation_residual < 1e-9);
    // part 1's own frame is not its rest pose (a fixed offset T0 after the hinge): with
    // the identity as rest nothing fits; with the first frame as rest the hinge is exact
    let (r0, t0) = (rot([0.3, -0.2, 0.5]), Vector3::new(0.01, 0.02, -0.03));
    let offset: Vec<_> = about_x.iter().map(|(r, t)| (r * r0, r * t0 + t)).collect();
    assert!(hoi4d::fit_hinge(&offset, rest).rotation_residual > 0.01);
    let fit = hoi4d::fit_hinge(&offset, offset[0]);
    assert_close(&fit.hinge.axis, &[1.0, 0.0, 0.0], 1e-9, "axis with a rest offset");
    assert!(fit.rotation_residual < 1e-9 && fit.translation_residual < 1e-9);
    // the axis wanders (a ball joint): the residual says so
    let wandering: Vec<_> =
        (0..20).map(|k| (rot([0.05 * k as f64, 0.03 * (k % 3) as f64, 0.0]), Vector3::zeros())).collect();
    let fit = hoi4d::fit_hinge(&wandering, rest);
    assert!(fit.rotation_residual > 0.01, "{}", fit.rotation_residual);
    // a slide along the axis is not a hinge either
    let sliding: Vec<_> =
        (0..20).map(|k| (rot([0.05 * k as f64, 0.0, 0.0]), Vector3::new(0.002 * k as f64, 0.0, 0.0))).collect();
    let fit = hoi4d::fit_hinge(&sliding, rest);
    assert!(fit.rotation_residual < 1e-9 && fit.translation_residual > 0.01, "{}", fit.translation_residual);
}

#[test]
fn broken_sources_name_the_file_and_the_field() {
    let hands = hands();
    let root = data("../pipeline/tests/fixtures/bad_sources");
    let cases: Json = serde_json::from_slice(&std::fs::read(root.join("cases.json")).unwrap()).unwrap();
    let grab = Grab::open(&root.join("grab"), grab_options(30.0)).unwrap();
    let hoi4d = Hoi4d::open(&root.join("hoi4d"), hoi4d_options()).unwrap();
    let mut seen = 0;
    for (id, case) in cases.as_object().unwrap() {
        let err = if id.starts_with("grab/") {
            let info = grab.sequences().iter().find(|s| &s.id == id).unwrap_or_else(|| panic!("{id}"));
            grab.load(info, &hands).unwrap_err()
        } else {
            let info = hoi4d.sequences().iter().find(|s| &s.id == id).unwrap_or_else(|| panic!("{id}"));
            hoi4d.load(info, &hands).unwrap_err()
        };
        let text = err.to_string();
        for key in ["file", "field"] {
            assert!(text.contains(case[key].as_str().unwrap()), "{id}: {key} missing from: {text}");
        }
        seen += 1;
    }
    assert_eq!(seen, 9);
}

#[test]
fn hoi4d_part_poses_as_lists_of_per_frame_tensors_load_like_stacked_arrays() {
    // data/make_bad_sources.py: one sequence twice, its part poses stacked (N20) and as
    // lists of per-frame tensors (N21)
    let hands = hands();
    let source = Hoi4d::open(&common::fixture("hoi4d_lists"), hoi4d_options()).unwrap();
    let load = |instance: &str| {
        let info = source.sequences().iter().find(|s| s.object == format!("pliers_{instance}")).unwrap();
        source.load(info, &hands).unwrap()
    };
    let (stacked, lists) = (load("N20"), load("N21"));
    assert_eq!(stacked.frames(), 12);
    assert_eq!(stacked.object_poses, lists.object_poses);
    assert_eq!(stacked.hands, lists.hands);
    assert_eq!(stacked.articulation, lists.articulation);
}

fn copy_without(from: &std::path::Path, to: &std::path::Path, skip: &str) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        let target = to.join(path.file_name().unwrap());
        if path.ends_with(skip) {
            continue;
        }
        if path.is_dir() {
            copy_without(&path, &target, skip);
        } else {
            std::fs::copy(&path, &target).unwrap();
        }
    }
}

#[test]
fn grab_without_its_personalised_templates_fails_closed_unless_the_mean_shape_is_asked_for() {
    let hands = hands();
    let root = std::env::temp_dir().join(format!("manidext-grab-no-templates-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    copy_without(&data("sample/grab"), &root, "subject_meshes");
    let source = Grab::open(&root, grab_options(30.0)).unwrap();
    let info = source.sequences().iter().find(|s| s.id == "grab/s1/cubesmall_lift").unwrap();
    let text = source.load(info, &hands).unwrap_err().to_string();
    assert!(text.contains("cubesmall_lift.npz"), "names the sequence file: {text}");
    assert!(text.contains("s1_lhand.ply") && text.contains("does not exist"), "names the missing template: {text}");
    assert!(text.contains("allow_mean_shape"), "says how to accept the mean shape: {text}");
    let allowed = Grab::open(&root, GrabOptions { allow_mean_shape: true, ..grab_options(30.0) }).unwrap();
    let raw = allowed.load(info, &hands).unwrap();
    assert_eq!(raw.shape_source, grab::MEAN_SHAPE);
    assert!(raw.models.iter().all(Option::is_none), "the shared model, nothing personalised");
    let _ = std::fs::remove_dir_all(&root);
}
