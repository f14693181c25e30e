//! The tensor MANO against `pipeline::hand` (f64, per frame, nalgebra: the code prep poses
//! with, itself checked against smplx) on random poses, both hands, nonzero betas and a
//! personalised template; its gradient against central differences of that f64 model; a
//! finite gradient at a degenerate 6D; vertex normals against normals summed in the test.

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Matrix3;
use pipeline::geometry::rng::SplitMix64;
use pipeline::geometry::rotation;
use pipeline::hand::{
    ForwardOptions, HandModels, HandParams, LoadOptions, ManoModel, Orient, Pose, SMPLX_FINGERTIPS, rodrigues,
};
use std::path::PathBuf;
use train::learn::mano::{HAND, JOINTS, Mano, SIXD_EPS};
use train::learn::reduce;

fn models() -> HandModels {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model");
    HandModels::load_dir(&dir, &LoadOptions::default()).unwrap()
}

struct Rng(SplitMix64);

impl Rng {
    /// Uniform in [-1, 1).
    fn next(&mut self) -> f64 {
        self.0.next_53() / (1u64 << 52) as f64 - 1.0
    }
}

/// A random hand: its 99-vector and the same hand as `pipeline::hand` parameters.
fn random_hand(rng: &mut Rng, betas: &[f64], spread: f64) -> (Vec<f64>, HandParams) {
    let rotations: Vec<Matrix3<f64>> =
        (0..16).map(|_| rodrigues([rng.next() * spread, rng.next() * spread, rng.next() * spread])).collect();
    let transl = [rng.next() * 0.2, rng.next() * 0.2, rng.next() * 0.2];
    let mut vector = transl.to_vec();
    for r in &rotations {
        vector.extend(rotation::encode(r));
    }
    let params = HandParams {
        betas: betas.to_vec(),
        global_orient: Orient::Matrix(rotations[0]),
        hand_pose: Pose::Matrices(rotations[1..].to_vec()),
        transl,
    };
    (vector, params)
}

fn tensor2(values: &[f64], shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values.iter().map(|&x| x as f32).collect::<Vec<f32>>(), shape), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn options() -> ForwardOptions {
    ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }
}

#[test]
fn posed_hands_match_pipeline_hand_on_random_poses_shapes_and_templates() {
    let device = Device::flex();
    let models = models();
    let mut rng = Rng(SplitMix64::new(12));
    for model in [&models.left, &models.right] {
        let mano = Mano::new(model, SMPLX_FINGERTIPS, &device).unwrap();
        let v = mano.num_vertices();
        let n = 6;
        let betas: Vec<Vec<f64>> = (0..n).map(|_| (0..10).map(|_| rng.next() * 2.0).collect()).collect();
        let hands: Vec<(Vec<f64>, HandParams)> = betas.iter().map(|b| random_hand(&mut rng, b, 1.5)).collect();
        // hands 3..6 on a personalised template (as GRAB's vtemp)
        let personal: Vec<[f64; 3]> =
            model.v_template.iter().map(|p| [p[0] * 1.05 + 0.001, p[1] * 0.97, p[2] + 0.002]).collect();
        let mut personal_model: ManoModel = model.clone();
        personal_model.v_template = personal.clone();
        let mut templates = Vec::new();
        for i in 0..n {
            let t = if i < 3 { &model.v_template } else { &personal };
            templates.extend(t.iter().flatten().copied());
        }
        let template =
            Tensor::<3>::from_data(TensorData::new(templates.iter().map(|&x| x as f32).collect(), [n, v, 3]), &device);
        let flat_betas: Vec<f64> = betas.iter().flatten().copied().collect();
        let flat_hands: Vec<f64> = hands.iter().flat_map(|(h, _)| h.clone()).collect();
        let shaped = mano.shape(Some(template), tensor2(&flat_betas, [n, 10], &device));
        let posed = mano.forward(tensor2(&flat_hands, [n, HAND], &device), &shaped);
        let (vertices, joints) = (values(posed.vertices), values(posed.joints));
        let mut worst = 0.0f64;
        for (i, (_, params)) in hands.iter().enumerate() {
            let reference = if i < 3 { model } else { &personal_model };
            let expected = reference.forward(params, &options()).unwrap();
            for (k, p) in expected.vertices.iter().enumerate() {
                for c in 0..3 {
                    worst = worst.max((vertices[(i * v + k) * 3 + c] - p[c]).abs());
                }
            }
            assert_eq!(expected.joints.len(), JOINTS);
            for (k, p) in expected.joints.iter().enumerate() {
                for c in 0..3 {
                    worst = worst.max((joints[(i * JOINTS + k) * 3 + c] - p[c]).abs());
                }
            }
        }
        assert!(worst < 1e-5, "{:?}: worst difference {worst} m", model.side);
    }
}

#[test]
fn the_gradient_matches_central_differences_of_the_f64_model() {
    let device = Device::flex().autodiff();
    let models = models();
    let model = &models.right;
    let mano = Mano::new(model, SMPLX_FINGERTIPS, &device).unwrap();
    let mut rng = Rng(SplitMix64::new(3));
    let betas: Vec<f64> = (0..10).map(|_| rng.next()).collect();
    let (hand, _) = random_hand(&mut rng, &betas, 1.0);
    // f = Σ w · vertices + Σ u · joints with fixed random weights
    let v = mano.num_vertices();
    let w: Vec<f64> = (0..v * 3).map(|_| rng.next()).collect();
    let u: Vec<f64> = (0..JOINTS * 3).map(|_| rng.next()).collect();
    let f64_objective = |h: &[f64]| {
        let mut rotations = Vec::new();
        for j in 0..16 {
            let x: [f64; 6] = h[3 + 6 * j..9 + 6 * j].try_into().unwrap();
            rotations.push(rotation::decode(&x));
        }
        let params = HandParams {
            betas: betas.clone(),
            global_orient: Orient::Matrix(rotations[0]),
            hand_pose: Pose::Matrices(rotations[1..].to_vec()),
            transl: [h[0], h[1], h[2]],
        };
        let out = model.forward(&params, &options()).unwrap();
        let a: f64 = out.vertices.iter().flatten().zip(&w).map(|(x, w)| x * w).sum();
        let b: f64 = out.joints.iter().flatten().zip(&u).map(|(x, u)| x * u).sum();
        a + b
    };
    let input = tensor2(&hand, [1, HAND], &device).require_grad();
    let shaped = mano.shape(None, tensor2(&betas, [1, 10], &device));
    let posed = mano.forward(input.clone(), &shaped);
    let objective = reduce::sum(posed.vertices * tensor2(&w, [v, 3], &device).reshape([1, v, 3]))
        + reduce::sum(posed.joints * tensor2(&u, [JOINTS, 3], &device).reshape([1, JOINTS, 3]));
    let gradient = values(input.grad(&objective.backward()).unwrap());
    let h = 1e-5;
    let mut worst = 0.0f64;
    let scale = gradient.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    for k in 0..HAND {
        let (mut plus, mut minus) = (hand.clone(), hand.clone());
        plus[k] += h;
        minus[k] -= h;
        let numeric = (f64_objective(&plus) - f64_objective(&minus)) / (2.0 * h);
        worst = worst.max((numeric - gradient[k]).abs());
    }
    assert!(scale > 1.0, "a gradient worth testing: max |g| = {scale}");
    assert!(worst < 2e-3 * scale, "worst |analytic − numeric| = {worst}, max |g| = {scale}");
}

#[test]
fn a_degenerate_6d_has_a_finite_gradient() {
    let device = Device::flex().autodiff();
    let models = models();
    let mano = Mano::new(&models.left, SMPLX_FINGERTIPS, &device).unwrap();
    // all zeros: every 6D vector degenerate, the hand collapses but stays finite
    let input = Tensor::<2>::zeros([2, HAND], &device).require_grad();
    let shaped = mano.shape(None, Tensor::zeros([2, 10], &device));
    let posed = mano.forward(input.clone(), &shaped);
    let vertices = values(posed.vertices.clone());
    assert!(vertices.iter().all(|x| x.is_finite()));
    let gradient = values(input.grad(&reduce::sum(posed.vertices).backward()).unwrap());
    assert!(gradient.iter().all(|g| g.is_finite()), "{gradient:?}");
    // the size of the 1/ε scale the normalisation allows, not more
    assert!(gradient.iter().all(|g| g.abs() < 1e3 / SIXD_EPS));
}

#[test]
fn vertex_normals_are_the_normalised_sums_of_the_adjacent_face_normals() {
    let device = Device::flex();
    let models = models();
    let model = &models.right;
    let mano = Mano::new(model, SMPLX_FINGERTIPS, &device).unwrap();
    let mut rng = Rng(SplitMix64::new(8));
    let (hand, params) = random_hand(&mut rng, &[0.5; 10], 0.8);
    let shaped = mano.shape(None, tensor2(&[0.5; 10], [1, 10], &device));
    let posed = mano.forward(tensor2(&hand, [1, HAND], &device), &shaped);
    let normals = values(mano.normals(posed.vertices));
    let vertices = model.forward(&params, &options()).unwrap().vertices;
    let mut sums = vec![nalgebra::Vector3::zeros(); vertices.len()];
    for f in &model.faces {
        let p = |k: usize| nalgebra::Vector3::from(vertices[f[k] as usize]);
        let n = (p(1) - p(0)).cross(&(p(2) - p(0)));
        for &k in f {
            sums[k as usize] += n;
        }
    }
    let mut worst = 0.0f64;
    for (k, s) in sums.iter().enumerate() {
        let s = s.normalize();
        for c in 0..3 {
            worst = worst.max((normals[k * 3 + c] - s[c]).abs());
        }
    }
    assert!(worst < 1e-3, "worst normal component difference {worst}");
    let unit: f64 = (0..vertices.len()).map(|k| (0..3).map(|c| normals[k * 3 + c].powi(2)).sum::<f64>()).sum::<f64>()
        / vertices.len() as f64;
    assert!((unit - 1.0).abs() < 1e-4, "unit length on average: {unit}");
}
