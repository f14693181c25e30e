//! MANO loading and LBS against hand-derived facts and a numpy LBS written from smplx's
//! lbs.py (data/make_fixtures.py records its posed vertices).

use crate::common;

use common::{assert_close, expected, f64s, fixture, rows3};
use nalgebra::{Matrix3, Vector3};
use pipeline::hand::{ForwardOptions, HandParams, LoadOptions, MANO_PARENTS, ManoModel, Orient, Pose, Side, rodrigues};

fn load(file: &str) -> ManoModel {
    ManoModel::load(&fixture(file), &LoadOptions { side: Some(Side::Right), ..LoadOptions::default() })
        .unwrap_or_else(|e| panic!("{file}: {e}"))
}

fn tips() -> ForwardOptions {
    let tips: Vec<usize> =
        expected()["mano"]["tips"].as_array().unwrap().iter().map(|t| t.as_u64().unwrap() as usize).collect();
    ForwardOptions { flat_hand_mean: false, fingertip_vertices: tips.try_into().unwrap() }
}

fn flat(v: &[[f64; 3]]) -> Vec<f64> {
    v.iter().flatten().copied().collect()
}

#[test]
fn three_layouts_load_the_same_model() {
    let mut py2 = load("mano/mano_py2.pkl");
    let mut plain = load("mano/mano_plain.pkl");
    let mut npz = load("mano/mano.npz");
    for m in [&mut py2, &mut plain, &mut npz] {
        m.source = None;
    }
    assert_eq!(py2.parents, MANO_PARENTS);
    assert_eq!(py2.num_vertices(), 60);
    assert_eq!(py2.num_betas, 10);
    assert_eq!(py2, plain, "py2 chumpy pickle vs chumpy-free pickle");
    assert_eq!(plain, npz, "pickle vs npz");
}

#[test]
fn matches_numpy_smplx_lbs() {
    let facts = expected();
    for file in ["mano/mano_py2.pkl", "mano/mano.npz"] {
        let model = load(file);
        for (k, case) in facts["mano"]["cases"].as_array().unwrap().iter().enumerate() {
            let go = f64s(&case["global_orient"]);
            let transl = f64s(&case["transl"]);
            let hand_pose = match case.get("pca") {
                Some(pca) => Pose::Pca(f64s(pca)),
                None => Pose::AxisAngle(f64s(&case["hand_pose"])),
            };
            let params = HandParams {
                betas: f64s(&case["betas"]),
                global_orient: Orient::AxisAngle([go[0], go[1], go[2]]),
                hand_pose,
                transl: [transl[0], transl[1], transl[2]],
            };
            let options = ForwardOptions { flat_hand_mean: case["flat_hand_mean"].as_bool().unwrap(), ..tips() };
            let out = model.forward(&params, &options).unwrap();
            assert_close(
                &flat(&out.vertices),
                &flat(&rows3(&case["vertices"])),
                1e-12,
                &format!("{file} case {k} vertices"),
            );
            assert_close(&flat(&out.joints), &flat(&rows3(&case["joints"])), 1e-12, &format!("{file} case {k} joints"));
        }
    }
}

#[test]
fn zero_parameters_give_the_template_and_regressed_joints() {
    let facts = expected();
    let model = load("mano/mano_py2.pkl");
    let out = model.forward(&HandParams::zero(), &ForwardOptions { flat_hand_mean: true, ..tips() }).unwrap();
    assert_close(&flat(&out.vertices), &flat(&rows3(&facts["mano"]["v_template"])), 1e-15, "vertices");
    assert_close(&flat(&out.joints[..16]), &flat(&rows3(&facts["mano"]["J"])), 1e-15, "joints");
}

#[test]
fn root_rotation_turns_about_the_wrist() {
    let model = load("mano/mano_plain.pkl");
    let r = [0.3, -1.1, 0.7];
    let t = [0.05, -0.02, 0.4];
    let params = HandParams { global_orient: Orient::AxisAngle(r), transl: t, ..HandParams::zero() };
    let out = model.forward(&params, &ForwardOptions { flat_hand_mean: true, ..tips() }).unwrap();
    // R by hand: axis-angle → matrix via the exponential series, not our rodrigues().
    let k = Vector3::from(r).cross_matrix();
    let mut rot = Matrix3::identity();
    let mut term = Matrix3::identity();
    for n in 1..40 {
        term = term * k / f64::from(n);
        rot += term;
    }
    let j0 = Vector3::from(model.rest_joints(&[]).unwrap()[0]);
    for (v, posed) in model.v_template.iter().zip(&out.vertices) {
        let want = rot * (Vector3::from(*v) - j0) + j0 + Vector3::from(t);
        assert_close(posed, want.as_slice(), 1e-12, "R(v − J0) + J0 + transl");
    }
}

#[test]
fn pca_and_hands_mean() {
    let model = load("mano/mano_py2.pkl");
    let coeffs: Vec<f64> = (0..9).map(|i| (f64::from(i) * 0.37).sin()).collect();
    // decoding = coeffs × first n rows of hands_components, by hand
    let mut by_hand = vec![0.0; 45];
    for (k, c) in coeffs.iter().enumerate() {
        for (d, slot) in by_hand.iter_mut().enumerate() {
            *slot += c * model.hands_components[k * 45 + d];
        }
    }
    assert_close(&model.decode_pca(&coeffs).unwrap(), &by_hand, 1e-15, "decode_pca");
    let base = HandParams { betas: vec![0.5, -0.2], ..HandParams::zero() };
    for flat_mean in [false, true] {
        let options = ForwardOptions { flat_hand_mean: flat_mean, ..tips() };
        let pca =
            model.forward(&HandParams { hand_pose: Pose::Pca(coeffs.clone()), ..base.clone() }, &options).unwrap();
        let full = model
            .forward(&HandParams { hand_pose: Pose::AxisAngle(by_hand.clone()), ..base.clone() }, &options)
            .unwrap();
        assert_close(&flat(&pca.vertices), &flat(&full.vertices), 1e-14, "PCA vs decoded axis-angle");
    }
    // flat_hand_mean = false adds hands_mean
    let pose: Vec<f64> = (0..45).map(|i| (f64::from(i) * 0.11).cos() * 0.3).collect();
    let with_mean: Vec<f64> = pose.iter().zip(&model.hands_mean).map(|(p, m)| p + m).collect();
    let relative = model
        .forward(
            &HandParams { hand_pose: Pose::AxisAngle(pose), ..base.clone() },
            &ForwardOptions { flat_hand_mean: false, ..tips() },
        )
        .unwrap();
    let absolute = model
        .forward(
            &HandParams { hand_pose: Pose::AxisAngle(with_mean.clone()), ..base.clone() },
            &ForwardOptions { flat_hand_mean: true, ..tips() },
        )
        .unwrap();
    assert_close(&flat(&relative.vertices), &flat(&absolute.vertices), 1e-14, "hands_mean added");
    // rotation matrices give the same hand as their axis-angle
    let matrices: Vec<Matrix3<f64>> = with_mean.chunks(3).map(|r| rodrigues([r[0], r[1], r[2]])).collect();
    let as_matrices = model
        .forward(
            &HandParams {
                hand_pose: Pose::Matrices(matrices),
                global_orient: Orient::Matrix(Matrix3::identity()),
                ..base
            },
            &ForwardOptions { flat_hand_mean: false, ..tips() },
        )
        .unwrap();
    assert_close(&flat(&as_matrices.vertices), &flat(&absolute.vertices), 1e-14, "matrix pose");
}

#[test]
fn joints_follow_forward_kinematics() {
    let model = load("mano/mano_plain.pkl");
    let betas = vec![1.0, -0.5, 0.25];
    let pose: Vec<f64> = (0..45).map(|i| ((f64::from(i) * 1.7).sin()) * 0.6).collect();
    let root = [0.4, 0.2, -0.9];
    let params = HandParams {
        betas: betas.clone(),
        global_orient: Orient::AxisAngle(root),
        hand_pose: Pose::AxisAngle(pose.clone()),
        transl: [0.1, 0.2, 0.3],
    };
    let options = ForwardOptions { flat_hand_mean: true, ..tips() };
    let out = model.forward(&params, &options).unwrap();
    let rest = model.rest_joints(&betas).unwrap();
    let local = |j: usize| {
        if j == 0 { rodrigues(root) } else { rodrigues([pose[3 * j - 3], pose[3 * j - 2], pose[3 * j - 1]]) }
    };
    let mut world = vec![Matrix3::identity(); 16];
    for j in 0..16 {
        world[j] = match MANO_PARENTS[j] {
            None => local(0),
            Some(p) => world[p] * local(j),
        };
    }
    for j in 1..16 {
        let p = MANO_PARENTS[j].unwrap();
        let bone_rest = Vector3::from(rest[j]) - Vector3::from(rest[p]);
        let bone_posed = Vector3::from(out.joints[j]) - Vector3::from(out.joints[p]);
        assert!((bone_rest.norm() - bone_posed.norm()).abs() < 1e-14, "bone {j} length");
        let child = Vector3::from(out.joints[p]) + world[p] * bone_rest;
        assert_close(&out.joints[j], child.as_slice(), 1e-14, "child follows parent");
    }
    // fingertip joints are the posed tip vertices
    for (k, &tip) in options.fingertip_vertices.iter().enumerate() {
        assert_eq!(out.joints[16 + k], out.vertices[tip]);
    }
    // batched = one by one, bit for bit: frames that differ, more than one chunk of
    // pose-corrective lanes, a partial last chunk, betas changing midway
    let frames: Vec<HandParams> = (0..37)
        .map(|f| HandParams {
            betas: if f < 20 { betas.clone() } else { vec![0.5, 0.1] },
            hand_pose: Pose::AxisAngle(pose.iter().map(|p| p * (1.0 + f64::from(f) / 10.0)).collect()),
            ..params.clone()
        })
        .collect();
    let batch = model.forward_batch(&frames, &options).unwrap();
    assert_eq!(batch.len(), frames.len());
    for (f, (b, p)) in batch.iter().zip(&frames).enumerate() {
        assert!(*b == model.forward(p, &options).unwrap(), "frame {f} batched");
    }
    assert!(batch[0] == out);
}

#[test]
fn left_shapedirs_fix_is_an_option() {
    let left = |fix| {
        ManoModel::load(&fixture("mano/mano.npz"), &LoadOptions { side: Some(Side::Left), fix_left_shapedirs: fix })
            .unwrap()
    };
    let (plain, fixed) = (left(false), left(true));
    let right =
        ManoModel::load(&fixture("mano/mano.npz"), &LoadOptions { side: Some(Side::Right), fix_left_shapedirs: true })
            .unwrap();
    assert_eq!(plain.shapedirs, right.shapedirs, "fix off by default / never on the right hand");
    let b = plain.num_betas;
    for v in 0..plain.num_vertices() {
        for c in 0..3 {
            for k in 0..b {
                let i = (v * 3 + c) * b + k;
                let want = if c == 0 { -plain.shapedirs[i] } else { plain.shapedirs[i] };
                assert_eq!(fixed.shapedirs[i], want);
            }
        }
    }
}

#[test]
fn bad_models_and_parameters() {
    let err = ManoModel::load(&fixture("mano/mano.npz"), &LoadOptions::default()).unwrap_err().to_string();
    assert!(err.contains("cannot tell the hand side"), "{err}");
    let err = ManoModel::load(
        &fixture("npy/object_dict.npy"),
        &LoadOptions { side: Some(Side::Left), ..LoadOptions::default() },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("object_dict.npy") && err.contains("no key \"v_template\""), "{err}");
    let model = load("mano/mano.npz");
    assert!(model.forward(&HandParams { betas: vec![0.0; 11], ..HandParams::zero() }, &tips()).is_err());
    assert!(
        model
            .forward(&HandParams { hand_pose: Pose::AxisAngle(vec![0.0; 44]), ..HandParams::zero() }, &tips())
            .is_err()
    );
    assert!(
        model
            .forward(&HandParams::zero(), &ForwardOptions::default())
            .unwrap_err()
            .to_string()
            .contains("fingertip vertex 744")
    );
    assert_eq!(Side::from_file_name(std::path::Path::new("/m/MANO_LEFT.pkl")), Some(Side::Left));
    assert_eq!(Side::from_file_name(std::path::Path::new("MANO_RIGHT.npz")), Some(Side::Right));
}

/// The stand-in hand is told from MANO by its right template's hash, whatever fix is applied
/// (prep refuses to pose real captures with it); the real MANO in `../shared/data/mano` is not
/// taken for it, and neither is the stand-in with one vertex moved by a micrometre.
#[test]
fn the_stand_in_hand_is_recognised_and_mano_is_not() {
    use pipeline::hand::HandModels;
    let stand_in = common::sample_hands();
    assert!(stand_in.is_stand_in(), "fingerprint {}", stand_in.fingerprint());
    let fixed = HandModels::load_dir(
        &common::data("hand_model"),
        &LoadOptions { fix_left_shapedirs: true, ..Default::default() },
    )
    .unwrap();
    assert!(fixed.is_stand_in());
    let mut moved = stand_in.clone();
    moved.right.v_template[100][1] += 1e-6;
    assert!(!moved.is_stand_in());
    if let Some(mano) = common::real_data("mano") {
        let real = HandModels::load_dir(&mano, &LoadOptions::default()).unwrap();
        assert!(!real.is_stand_in(), "the real MANO taken for the stand-in");
    }
}
