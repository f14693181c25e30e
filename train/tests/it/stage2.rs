//! Stage 2 on windows of the embedded sample and on hand-made scenes: the stored hands
//! rebuild the vertices prep labelled (GRAB templates included), the residual of the true
//! hands equals `w_i (h_i − o_{j*})` computed here from the Parquet columns with
//! `pipeline::hand` (f64), the penetration, attraction and consistency terms behave as
//! their definitions say, absent hands add nothing, the masking rates are right, and a
//! tiny model overfits one sequence.

use crate::common;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use common::prepared;
use nalgebra::Vector3;
use pipeline::geometry::rng::SplitMix64;
use pipeline::geometry::rotation;
use pipeline::hand::{ForwardOptions, HandParams, ManoModel, Orient, Pose, SMPLX_FINGERTIPS};
use std::sync::Arc;
use train::data::{PrepData, Values, Window};
use train::learn::diffusion::{DIFFUSION_STEPS, Schedule};
use train::learn::mano::{HAND, Mano};
use train::learn::model::DenoiserConfig;
use train::learn::stage2::{self, COLUMNS, Stage2, Stage2Config, TARGET};
use train::run::{Stage, TrainConfig, hand_model_of};

fn windows(data: &Arc<PrepData>, picks: &[(&str, usize)]) -> Vec<Window> {
    windows_of(data, picks, 120, &[])
}

/// Windows of `length` frames with stage 2's columns and `extra` ones.
fn windows_of(data: &Arc<PrepData>, picks: &[(&str, usize)], length: usize, extra: &[&str]) -> Vec<Window> {
    let columns: Vec<&str> = COLUMNS.iter().chain(extra).copied().collect();
    common::windows_of(data, picks, length, &columns)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect()
}

fn scalar(t: Tensor<1>) -> f64 {
    values(t)[0]
}

fn open(data: &PrepData, stage2: Stage2Config, device: &Device) -> Stage2 {
    Stage2::open(data, &TrainConfig { stage2, ..TrainConfig::default() }, device).unwrap()
}

fn f32s<'a>(w: &'a Window, name: &str) -> &'a [f32] {
    match &w.columns[name].1 {
        Values::F32(v) => v,
        _ => panic!(),
    }
}

fn u16s<'a>(w: &'a Window, name: &str) -> &'a [u16] {
    match &w.columns[name].1 {
        Values::U16(v) => v,
        _ => panic!(),
    }
}

/// The hand of frame `f`, side `h` posed in f64 by `pipeline::hand` from the stored
/// columns alone: the 99-vector, the row's betas, the sequence's template.
fn posed_f64(data: &PrepData, w: &Window, model: &ManoModel, f: usize, h: usize) -> Vec<[f64; 3]> {
    let hand = &f32s(w, "hand")[(2 * f + h) * HAND..(2 * f + h + 1) * HAND];
    let betas = &f32s(w, "betas")[(2 * f + h) * 10..(2 * f + h + 1) * 10];
    let rotations: Vec<_> = (0..16)
        .map(|j| {
            let x: [f64; 6] = std::array::from_fn(|k| f64::from(hand[3 + 6 * j + k]));
            rotation::decode(&x)
        })
        .collect();
    let mut model = model.clone();
    if let Some(id) = &data.sequences[w.at.sequence].hand_template[h] {
        model.v_template = data.templates[id].chunks(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect();
    }
    let params = HandParams {
        betas: betas.iter().map(|&b| f64::from(b)).collect(),
        global_orient: Orient::Matrix(rotations[0]),
        hand_pose: Pose::Matrices(rotations[1..].to_vec()),
        transl: [0, 1, 2].map(|k| f64::from(hand[k])),
    };
    model.forward(&params, &ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }).unwrap().vertices
}

/// Object point q of frame f: basis + bps_center + bps.
fn object_point(data: &PrepData, w: &Window, f: usize, q: usize) -> Vector3<f64> {
    let basis = &data.bases[&data.sequences[w.at.sequence].dataset];
    let (center, bps) = (f32s(w, "bps_center"), f32s(w, "bps"));
    Vector3::from_fn(|k, _| f64::from(basis[q * 3 + k] + center[f * 3 + k] + bps[f * 1536 + q * 3 + k]))
}

#[test]
fn stored_hands_rebuild_the_vertices_prep_labelled_and_the_residual_is_w_times_h_minus_o() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let stage = open(&data, Stage2Config::default(), &device);
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    // GRAB (personalised templates) and ARCTIC (per-frame betas)
    let w = windows_of(&data, &[("grab/s1/cylinder", 0), ("arctic/s01/box_use", 0)], 120, &["distance"]);
    assert!(data.sequences[w[0].at.sequence].hand_template[1].is_some(), "the GRAB clip has a template");
    let contexts = stage2::contexts(&data, &w);
    let batch = stage.batch(&w, &contexts, &device);
    let keep = Tensor::<2>::ones([2, 120], &device);
    let residual = values(stage.residual(&batch.z, &batch, &keep));
    let posed: Vec<Vec<f64>> = (0..2)
        .map(|s| {
            values(
                stage.mano()[s]
                    .forward(batch.z.clone().narrow(2, s * HAND, HAND).reshape([240, HAND]), &batch.shaped[s])
                    .vertices,
            )
        })
        .collect();
    let (mut worst_vertex, mut worst_distance, mut worst_residual, mut checked) = (0.0f64, 0.0f64, 0.0f64, 0);
    for (b, win) in w.iter().enumerate() {
        let present = match &win.columns["hand_present"].1 {
            Values::Bool(p) => p.clone(),
            _ => panic!(),
        };
        let frames = win.valid.iter().filter(|v| **v).count();
        for f in (0..frames).step_by(7) {
            for h in 0..2 {
                if !present[2 * f + h] {
                    continue;
                }
                checked += 1;
                let model = if h == 0 { &models.left } else { &models.right };
                let expected = posed_f64(&data, win, model, f, h);
                let row = b * 120 + f;
                for (i, p) in expected.iter().enumerate() {
                    for k in 0..3 {
                        worst_vertex = worst_vertex.max((posed[h][(row * 778 + i) * 3 + k] - p[k]).abs());
                    }
                }
                // prep's labels: distance[q] = |o_q − v[nearest_vertex[q]]|
                let (near, distance) = (u16s(win, "nearest_vertex"), f32s(win, "distance"));
                for q in 0..512 {
                    let at = (2 * f + h) * 512 + q;
                    let o = object_point(&data, win, f, q);
                    let d = (o - Vector3::from(expected[near[at] as usize])).norm();
                    worst_distance = worst_distance.max((d - f64::from(distance[at])).abs());
                }
                // r_i = w_i (h_i − o_{j*(i)}) from the shards' correspondence and weights
                let (corr, weight) = (u16s(win, "correspondence"), f32s(win, "correspondence_weight"));
                for (i, p) in expected.iter().enumerate() {
                    let at = (2 * f + h) * 778 + i;
                    let wi = f64::from(weight[at]);
                    let r = if wi > 0.0 {
                        (Vector3::from(*p) - object_point(&data, win, f, corr[at] as usize)) * wi
                    } else {
                        Vector3::zeros()
                    };
                    for k in 0..3 {
                        let got = residual[((b * 120 + f) * 2 * 778 * 3) + (h * 778 + i) * 3 + k];
                        worst_residual = worst_residual.max((got - r[k]).abs());
                    }
                }
            }
        }
    }
    assert!(checked >= 10, "{checked} hands checked");
    assert!(worst_vertex < 1e-5, "tensor MANO of the stored hands vs pipeline::hand: {worst_vertex} m");
    assert!(worst_distance < 2e-5, "prep's distance labels from the rebuilt hands: {worst_distance} m");
    assert!(worst_residual < 1e-5, "residual: {worst_residual}");
}

#[test]
fn absent_hands_and_padding_add_nothing_and_true_hands_are_consistent() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let stage = open(&data, Stage2Config::default(), &device);
    // GRAB: 50 of 120 frames valid; HOI4D: no left hand
    let w = windows(&data, &[("grab/s1/cylinder", 0), ("hoi4d/", 0)]);
    let batch = stage.batch(&w, &stage2::contexts(&data, &w), &device);
    let truth = stage.loss(batch.z.clone(), &batch, true);
    for (name, term) in stage2::TERMS.iter().zip(&truth.terms) {
        let v = scalar(term.clone());
        assert!(v.is_finite(), "{name} = {v}");
        // the true hands: no data, joint or velocity error, no attraction (but for the
        // 1 µm that keeps the distance's gradient finite at 0)
        if ["data", "joints", "velocity"].contains(name) {
            assert!(v.abs() < 1e-9, "{name} of the true hands = {v}");
        }
        if *name == "attraction" {
            assert!(v.abs() < 2e-6, "{name} of the true hands = {v}");
        }
    }
    // prep's contact is exp(−d²/2σ²) of the true distance: the true hands sit at P2D(C)
    let consistency = scalar(truth.terms[4].clone());
    assert!(consistency < 2e-5, "consistency of the true hands = {consistency} m");
    // a prediction moved 1 cm: every term but penetration grows
    let mut shift = vec![0f32; 2 * 120 * TARGET];
    let mut garbage = shift.clone();
    for row in 0..240 {
        for h in 0..2 {
            shift[row * TARGET + h * HAND] = 0.01;
        }
        let (b, f) = (row / 120, row % 120);
        for k in 0..TARGET {
            // padded frames of the GRAB window, and HOI4D's absent left hand
            if (b == 0 && !w[0].valid[f]) || (b == 1 && k < HAND) {
                garbage[row * TARGET + k] = 5.0;
            }
        }
    }
    let t = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [2, 120, TARGET]), &device);
    let moved = stage.loss(batch.z.clone() + t(shift.clone()), &batch, true);
    for k in [0, 1, 3, 4] {
        assert!(scalar(moved.terms[k].clone()) > 1e-6, "{} grows", stage2::TERMS[k]);
    }
    let junk = stage.loss(batch.z.clone() + t(shift) + t(garbage), &batch, true);
    for (k, name) in stage2::TERMS.iter().enumerate() {
        assert_eq!(
            scalar(moved.terms[k].clone()),
            scalar(junk.terms[k].clone()),
            "{name}: padding and absent hands add nothing"
        );
    }
}

#[test]
fn attraction_is_zero_without_weights_and_no_contact_gives_finite_terms() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let stage = open(&data, Stage2Config::default(), &device);
    let mut w = windows(&data, &[("arctic/s01/box_use", 0)]);
    for name in ["correspondence_weight", "contact"] {
        if let Values::F32(v) = &mut w[0].columns.get_mut(name).unwrap().1 {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
    }
    let batch = stage.batch(&w, &stage2::contexts(&data, &w), &device);
    let mut shift = vec![0f32; 120 * TARGET];
    for row in 0..120 {
        shift[row * TARGET + 1] = 0.02;
    }
    let z_hat = batch.z.clone() + Tensor::<3>::from_data(TensorData::new(shift, [1, 120, TARGET]), &device);
    let loss = stage.loss(z_hat, &batch, true);
    assert_eq!(scalar(loss.terms[3].clone()), 0.0, "attraction with all weights 0");
    assert_eq!(scalar(loss.terms[4].clone()), 0.0, "consistency with all C 0");
    assert!(scalar(loss.total).is_finite());
    let keep = Tensor::<2>::ones([1, 120], &device);
    assert!(values(stage.residual(&batch.z, &batch, &keep)).iter().all(|r| *r == 0.0), "no weight, no residual");
}

/// The 99-vector of the hand at rest: no translation, identity rotations (6D `[1,0,0,0,1,0]`).
fn rest_hand() -> Vec<f32> {
    let mut rest = vec![0f32; HAND];
    for j in 0..16 {
        rest[3 + 6 * j] = 1.0;
        rest[3 + 6 * j + 4] = 1.0;
    }
    rest
}

/// 512 points on a 8×8×8 grid in the box `center ± half`.
fn grid(center: [f64; 3], half: f64) -> Vec<f32> {
    let mut points = Vec::new();
    for i in 0..8 {
        for j in 0..8 {
            for k in 0..8 {
                for (c, n) in [i, j, k].iter().enumerate() {
                    points.push((center[c] + half * (2.0 * *n as f64 / 7.0 - 1.0)) as f32);
                }
            }
        }
    }
    points
}

#[test]
fn penetration_is_zero_away_from_a_box_positive_inside_it_and_a_step_pushes_the_hand_out() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex().autodiff();
    let stage = open(&data, Stage2Config::default(), &device);
    let mano: &Mano = &stage.mano()[1];
    let shaped = mano.shape(None, Tensor::zeros([1, 10], &device));
    // the rest hand (identity rotations): the palm's centroid
    let rest = rest_hand();
    let rest_vertices =
        values(mano.forward(Tensor::from_data(TensorData::new(rest.clone(), [1, HAND]), &device), &shaped).vertices);
    let centroid: [f64; 3] = std::array::from_fn(|k| (0..778).map(|i| rest_vertices[i * 3 + k]).sum::<f64>() / 778.0);
    let mask = Tensor::<1>::ones([1], &device);
    let pen = |hand: &[f32], center: [f64; 3], half: f64| {
        let input = Tensor::<2>::from_data(TensorData::new(hand.to_vec(), [1, HAND]), &device).require_grad();
        let vertices = mano.forward(input.clone(), &shaped).vertices;
        let points: Vec<[f64; 3]> = grid(center, half).chunks(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect();
        let (depth, hands) = stage.penetration(&vertices, &|_| points.clone(), &mask, 1);
        (depth, hands as f64, input)
    };
    // far away: nothing inside
    let (sum, count, _) = pen(&rest, [centroid[0] + 1.0, centroid[1], centroid[2]], 0.02);
    assert_eq!((scalar(sum), count), (0.0, 0.0));
    // a box through the hand's middle: points inside the hand, a positive depth
    let (sum, count, input) = pen(&rest, centroid, 0.03);
    let (before, inside) = (scalar(sum.clone()), count);
    assert!(before > 0.0 && inside == 1.0, "depth {before}, {inside} hands with points inside");
    // 1 mm-sized steps along the gradient of the summed depth: down it the depth falls, up
    // it the depth grows
    let gradient = values(input.grad(&sum.backward()).unwrap());
    let norm = gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
    assert!(norm > 0.0);
    let step = |sign: f64| -> Vec<f32> {
        rest.iter().zip(&gradient).map(|(x, g)| x + (sign * 0.001 * g / norm) as f32).collect()
    };
    let (down, down_inside, _) = pen(&step(-1.0), centroid, 0.03);
    let (up, _, _) = pen(&step(1.0), centroid, 0.03);
    let (down, up) = (scalar(down), scalar(up));
    assert!(down < before, "down the gradient: {before} → {down} ({down_inside} hands with points inside)");
    assert!(up > before, "up the gradient: {before} → {up}");
}

#[test]
fn masking_rates_are_those_of_the_config() {
    let mut rng = SplitMix64::new(4);
    let (samples, length) = (10_000, 120);
    let keep = stage2::masking(&mut rng, samples, length, 0.2, 0.3);
    let whole = (0..samples).filter(|s| keep[s * length..(s + 1) * length].iter().all(|&k| k == 0.0)).count();
    let partial: Vec<usize> = (0..samples).filter(|s| keep[s * length..(s + 1) * length].contains(&1.0)).collect();
    let zeroed =
        partial.iter().map(|s| keep[s * length..(s + 1) * length].iter().filter(|&&k| k == 0.0).count()).sum::<usize>();
    let sample_rate = whole as f64 / samples as f64;
    let frame_rate = zeroed as f64 / (partial.len() * length) as f64;
    assert!((sample_rate - 0.2).abs() < 0.01, "samples zeroed: {sample_rate}");
    assert!((frame_rate - 0.3).abs() < 0.01, "frames zeroed otherwise: {frame_rate}");
}

#[test]
fn a_hand_model_that_does_not_match_the_embedding_is_refused() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    let mano = [0, 1]
        .map(|s| Mano::new(if s == 0 { &models.left } else { &models.right }, SMPLX_FINGERTIPS, &device).unwrap());
    let short = &data.embedding[..700 * data.embedding_dim];
    let e = Stage2::new(Stage2Config::default(), short, data.embedding_dim, mano, 0.01, &device).unwrap_err();
    assert!(e.contains("778") && e.contains("700"), "{e}");
}

#[test]
fn a_tiny_model_overfits_one_sequence() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex().autodiff();
    device.seed(3);
    let config = Stage2Config { mask_sample: 0.0, mask_frame: 0.0, ..Stage2Config::default() };
    let stage = open(&data, config, &device);
    let w = windows_of(&data, &[("arctic/s01/box_use", 0)], 48, &[]);
    let batch = stage.batch(&w, &stage2::contexts(&data, &w), &device);
    let schedule = Schedule::cosine(DIFFUSION_STEPS);
    let mut model = DenoiserConfig::new(TARGET, stage.condition_width())
        .with_latent(64)
        .with_layers(1)
        .with_heads(2)
        .with_feed_forward(128)
        .with_dropout(0.0)
        .init(&device)
        .unwrap();
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let keep = Tensor::<2>::ones([1, 48], &device);
    let t = [20usize];
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..150 {
        let noise = Tensor::<3>::zeros(batch.z.dims(), &device);
        let z_t = schedule.q_sample(batch.z.clone(), &t, noise);
        let condition = stage.condition(&z_t, &batch, &keep);
        let z_hat = model.forward(z_t, &schedule.timesteps_of(&t), condition, batch.valid.clone());
        let loss = stage.loss(z_hat, &batch, false);
        last = scalar(loss.total.clone());
        first.get_or_insert(last);
        let grads = GradientsParams::from_grads(loss.total.backward(), &model);
        model = optimizer.step(2e-3, model, grads);
    }
    let first = first.unwrap();
    println!("stage-2 loss {first} → {last}");
    assert!(last * 10.0 < first, "stage-2 loss {first} → {last}");
    let _ = model.num_params();
}

#[test]
fn correspondences_from_the_true_maps_equal_the_shards() {
    let _device = common::device_lock();
    // maps given as values (as stage 1's samples will be): C and E_map = E[nearest_vertex]
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let dim = data.embedding_dim;
    let w = windows(&data, &[("arctic/s01/box_use", 0), ("grab/s1/cylinder", 0)]);
    let (mut frames_checked, mut weighted) = (0, 0);
    for win in &w {
        let present = match &win.columns["hand_present"].1 {
            Values::Bool(p) => p.clone(),
            _ => panic!(),
        };
        let (c, near) = (f32s(win, "contact"), u16s(win, "nearest_vertex"));
        let (corr, weight) = (u16s(win, "correspondence"), f32s(win, "correspondence_weight"));
        let frames = win.valid.iter().filter(|v| **v).count();
        for f in (0..frames).step_by(5) {
            for h in 0..2 {
                if !present[2 * f + h] {
                    continue;
                }
                let at = (2 * f + h) * 512;
                let contact = &c[at..at + 512];
                let map: Vec<f32> = near[at..at + 512]
                    .iter()
                    .flat_map(|&i| data.embedding[i as usize * dim..(i as usize + 1) * dim].iter().copied())
                    .collect();
                let (j, wi) = stage2::correspondence_from_maps(&data.embedding, dim, contact, &map);
                let stored = (2 * f + h) * 778;
                assert_eq!(j, corr[stored..stored + 778], "frame {f} hand {h}: j*");
                for (a, b) in wi.iter().zip(&weight[stored..stored + 778]) {
                    assert!((a - b).abs() < 1e-6, "frame {f} hand {h}: w {a} vs {b}");
                }
                weighted += wi.iter().filter(|x| **x > 0.0).count();
                // i*(j) from the map: the nearest vertex itself
                assert_eq!(stage2::nearest_embedding(&data.embedding, dim, &map), near[at..at + 512]);
                frames_checked += 1;
            }
        }
    }
    assert!(frames_checked >= 10 && weighted > 0, "{frames_checked} hands, {weighted} weights > 0");
}

#[test]
fn each_term_is_its_definition_computed_here_for_hands_moved_by_a_known_translation() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let lambda = stage2::Stage2Weights {
        data: 0.5,
        joints: 2.0,
        velocity: 3.0,
        attraction: 0.25,
        consistency: 4.0,
        penetration: 1.0,
    };
    let stage = open(&data, Stage2Config { loss: lambda.clone(), ..Stage2Config::default() }, &device);
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    // GRAB: 50 of 120 frames valid; HOI4D: no left hand
    let w = windows(&data, &[("grab/s1/cylinder", 0), ("hoi4d/", 0)]);
    let batch = stage.batch(&w, &stage2::contexts(&data, &w), &device);
    // ẑ: every hand of frame f moved by δ_f along x (its 99-vector's translation), so that
    // every vertex and joint moves by exactly δ_f
    // (the right hand twice the left's, so that a side mixed up shows)
    let delta = |f: usize, h: usize| 0.002 * (1 + f % 4) as f64 * (1 + h) as f64;
    let mut shift = vec![0f32; 2 * 120 * TARGET];
    for row in 0..240 {
        for h in 0..2 {
            shift[row * TARGET + h * HAND] = delta(row % 120, h) as f32;
        }
    }
    let z_hat = batch.z.clone() + Tensor::<3>::from_data(TensorData::new(shift, [2, 120, TARGET]), &device);
    let loss = stage.loss(z_hat, &batch, false);
    let got: Vec<f64> = loss.terms.iter().map(|t| scalar(t.clone())).collect();
    // by hand: sums over the valid frames' present hands
    let sigma = data.manifest.config.contact_sigma;
    let (mut hands, mut pairs) = (0usize, 0usize);
    let (mut squared, mut step_squared, mut attraction, mut weights) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut consistency, mut contacts) = (0.0f64, 0.0f64);
    for win in &w {
        let Values::Bool(present) = &win.columns["hand_present"].1 else { panic!() };
        let used = |f: usize, h: usize| f < 120 && win.valid[f] && present[2 * f + h];
        for f in 0..120 {
            for h in 0..2 {
                if !used(f, h) {
                    continue;
                }
                hands += 1;
                squared += delta(f, h).powi(2);
                if used(f + 1, h) {
                    pairs += 1;
                    step_squared += (delta(f + 1, h) - delta(f, h)).powi(2);
                }
                let weight = &f32s(win, "correspondence_weight")[(2 * f + h) * 778..(2 * f + h + 1) * 778];
                let total: f64 = weight.iter().map(|&x| f64::from(x)).sum();
                attraction += total * delta(f, h);
                weights += total;
                // consistency: Σ_j C_j |‖h_{i*(j)}(ẑ) − o_j‖ − P2D(C_j)| over Σ_j C_j, the
                // hand posed here by pipeline::hand and moved by δ_f
                let model = if h == 0 { &models.left } else { &models.right };
                let posed = posed_f64(&data, win, model, f, h);
                let (c, near) = (f32s(win, "contact"), u16s(win, "nearest_vertex"));
                for q in 0..512 {
                    let at = (2 * f + h) * 512 + q;
                    let cj = f64::from(c[at]);
                    let v = posed[near[at] as usize];
                    let moved = Vector3::new(v[0] + delta(f, h), v[1], v[2]);
                    let p2d = (-2.0 * sigma * sigma * cj.max(1e-6).ln()).max(0.0).sqrt();
                    consistency += cj * ((moved - object_point(&data, win, f, q)).norm() - p2d).abs();
                    contacts += cj;
                }
            }
        }
    }
    let want = [
        squared / (hands as f64 * 99.0),   // one of the 99 values moved by δ
        squared / hands as f64 / 3.0,      // each joint moved by δ along x
        step_squared / pairs as f64 / 3.0, // consecutive joints' change
        attraction / weights,              // every vertex moved by δ
        consistency / contacts,
        0.0, // not asked for
    ];
    for ((name, g), e) in stage2::TERMS.iter().zip(&got).zip(want) {
        let tolerance = if *name == "consistency" { 2e-6 } else { 1e-5 * e.abs() + 1e-7 };
        assert!((g - e).abs() <= tolerance, "{name}: {g} vs {e} computed here");
    }
    assert!(want[..5].iter().all(|&x| x > 0.0), "{want:?}");
    let total: f64 = got.iter().zip(lambda.as_array()).map(|(t, l)| t * l).sum();
    assert!((scalar(loss.total) - total).abs() <= 1e-5 * total, "the total is Σ λ·term");
}

#[test]
fn each_baseline_switch_removes_exactly_its_part_of_the_condition_and_a_zero_weight_its_term() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let dim = data.embedding_dim;
    let w = windows(&data, &[("arctic/s01/box_use", 0)]);
    let full = open(&data, Stage2Config::default(), &device);
    let batch = full.batch(&w, &stage2::contexts(&data, &w), &device);
    // noisy hands, so that the residual is not that of the true hands
    let mut rng = SplitMix64::new(9);
    let noise: Vec<f32> =
        (0..120 * TARGET).map(|_| (rng.next_53() / (1u64 << 53) as f64 - 0.5) as f32 * 0.02).collect();
    let z_t = batch.z.clone() + Tensor::<3>::from_data(TensorData::new(noise, [1, 120, TARGET]), &device);
    let keep = Tensor::<2>::ones([1, 120], &device);
    let whole: Vec<f32> = full.condition(&z_t, &batch, &keep).into_data().try_to_vec().unwrap();
    // the parts of the full condition per frame: ψ, C, E_map, r
    let widths = [stage1_condition(), 1024, 1024 * dim, 2 * 778 * 3];
    let wide: usize = widths.iter().sum();
    assert_eq!(full.condition_width(), wide);
    let part = |f: usize, p: usize| {
        let from = f * wide + widths[..p].iter().sum::<usize>();
        &whole[from..from + widths[p]]
    };
    let configs = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs");
    for (name, parts) in [
        ("stage2_mdm", vec![0]),
        ("stage2_cmap", vec![0, 1]),
        ("stage2_cemap", vec![0, 1, 2]),
        ("stage2_cemap_star", vec![0, 1, 2]),
        ("stage2_manidext", vec![0, 1, 2, 3]),
    ] {
        let config = TrainConfig::load(&configs.join(format!("{name}.toml"))).unwrap();
        let stage = open(&data, config.stage2.clone(), &device);
        let mine = stage.batch(&w, &stage2::contexts(&data, &w), &device);
        let got: Vec<f32> = stage.condition(&z_t, &mine, &keep).into_data().try_to_vec().unwrap();
        let want: Vec<f32> = (0..120).flat_map(|f| parts.iter().flat_map(move |&p| part(f, p).to_vec())).collect();
        assert_eq!(stage.condition_width(), parts.iter().map(|&p| widths[p]).sum::<usize>(), "{name}");
        assert!(got == want, "{name}: the condition is exactly the parts {parts:?} of ManiDext's");
        // every term is measured (and logged); a zero weight removes it from the total,
        // which is Σ λ·term
        let z_hat = z_t.clone();
        let loss = stage.loss(z_hat, &mine, false);
        let terms: Vec<f64> = loss.terms.iter().map(|t| scalar(t.clone())).collect();
        let lambda = config.stage2.loss.as_array();
        for k in [3, 4] {
            assert!(terms[k] > 0.0, "{name}: {} is measured", stage2::TERMS[k]);
        }
        let total: f64 = terms.iter().zip(lambda).map(|(t, l)| t * l).sum();
        assert!((scalar(loss.total) - total).abs() <= 1e-5 * total, "{name}: total");
        let with_all: f64 =
            terms.iter().zip(train::learn::stage2::Stage2Weights::default().as_array()).map(|(t, l)| t * l).sum();
        if lambda[3] == 0.0 {
            assert!(with_all > total * (1.0 + 1e-3), "{name}: the zero weights take their terms out of the total");
        }
    }
}

fn stage1_condition() -> usize {
    train::learn::stage1::CONDITION
}

/// The generalised winding number of a closed mesh about `p` (the solid angles of its
/// triangles over 4π, Van Oosterom and Strackee's formula): 1 inside, 0 outside.
fn winding_number(vertices: &[[f64; 3]], faces: &[[u32; 3]], p: &[f64; 3]) -> f64 {
    let mut total = 0.0;
    for f in faces {
        let [a, b, c] = f.map(|i| Vector3::from(vertices[i as usize]) - Vector3::from(*p));
        let (la, lb, lc) = (a.norm(), b.norm(), c.norm());
        let numerator = a.dot(&b.cross(&c));
        let denominator = la * lb * lc + a.dot(&b) * lc + b.dot(&c) * la + c.dot(&a) * lb;
        total += 2.0 * numerator.atan2(denominator);
    }
    total / (4.0 * std::f64::consts::PI)
}

#[test]
fn the_penetration_inside_test_agrees_with_the_winding_number_of_the_closed_hand_away_from_its_surface() {
    let _device = common::device_lock();
    use train::eval::solid::{Closure, Solid};
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    let w = windows(&data, &[("arctic/s01/box_use", 0)]);
    let (mut compared, mut inside, mut differ) = (0usize, 0usize, Vec::new());
    for (h, f) in [(1usize, 30usize), (0, 60)] {
        let model = if h == 0 { &models.left } else { &models.right };
        // a grasping hand of the data, posed by pipeline::hand
        let hand = posed_f64(&data, &w[0], model, f, h);
        let closure = Closure::new(778, &model.faces).unwrap();
        let closed = closure.close(&hand);
        let solid = Solid::new(closed.clone(), closure.faces.clone(), 0.005);
        let (lo, hi) = hand.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
            (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
        });
        let n = 24;
        let points: Vec<[f64; 3]> = (0..n * n * n)
            .map(|i| {
                let ijk = [i % n, (i / n) % n, i / (n * n)];
                std::array::from_fn(|k| lo[k] - 0.01 + (hi[k] - lo[k] + 0.02) * (ijk[k] as f64 + 0.5) / n as f64)
            })
            .collect();
        let found = stage2::inside_points(&hand, &closure, &points);
        for (p, nearest) in points.iter().zip(&found) {
            if solid.surface_distance(p) <= 0.003 {
                continue;
            }
            compared += 1;
            let parity = winding_number(&closed, &closure.faces, p) > 0.5;
            assert_eq!(parity, solid.contains(p), "the winding number and ray parity at {p:?}");
            inside += usize::from(parity);
            if nearest.is_some() != parity {
                differ.push((h, *p, parity));
            }
            // and the vertex the depth is measured to is the nearest one (by brute force)
            if let Some(i) = nearest {
                let d = |v: &[f64; 3]| (0..3).map(|k| (v[k] - p[k]).powi(2)).sum::<f64>();
                assert!(hand.iter().all(|v| d(&hand[*i]) <= d(v)), "the nearest vertex of {p:?}");
            }
        }
    }
    println!("{compared} points more than 3 mm from the surface, {inside} inside, {} differ", differ.len());
    assert!(inside > 100, "{inside} points inside the hands");
    assert!(
        differ.is_empty(),
        "the loss's inside test and ray parity differ at {} points: {:?}",
        differ.len(),
        &differ[..differ.len().min(5)]
    );
}

/// Sets a denoiser's output layer to a constant: weight 0, bias `z` (per frame).
struct ConstantOutput {
    path: Vec<String>,
    z: Vec<f32>,
    mapped: Vec<String>,
}

impl burn::module::ModuleMapper for ConstantOutput {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_owned());
    }

    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        // the denoiser's own `output` field (attention layers have `output`s deeper down)
        if self.path.first().map(String::as_str) != Some("output") {
            return param;
        }
        self.mapped.push(format!("{:?} {D}", self.path));
        let z = self.z.clone();
        param.map(
            move |t| {
                if D == 1 { Tensor::from_data(TensorData::new(z, t.shape()), &t.device()) } else { t.zeros_like() }
            },
        )
    }
}

#[test]
fn the_stage_counts_penetration_from_its_start_step() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    device.seed(2);
    let mut config = TrainConfig::default();
    config.stage2.pen_start = 10.0; // a step
    let stage = <Stage2 as train::run::Stage>::open(&data, &config, &device).unwrap();
    let w = windows(&data, &[("arctic/s01/box_use", 0)]);
    // the rest hand (identity rotations) moved so that its vertices' centroid, which lies in
    // the palm, is a point of the object's surface more than 1.5 cm from every BPS point of
    // frame 0 (the object barely moves in its own frame)
    let entry = &data.sequences[w[0].at.sequence];
    let angle0 = f64::from(f32s(&w[0], "articulation")[0]);
    let bps0: Vec<Vector3<f64>> = (0..512).map(|q| object_point(&data, &w[0], 0, q)).collect();
    let o = stage
        .surface(&entry.dataset, &entry.object, angle0)
        .unwrap()
        .into_iter()
        .map(Vector3::from)
        .find(|p| bps0.iter().all(|b| (b - p).norm() > 0.015))
        .unwrap();
    let mano = &stage.mano()[1];
    let shaped = mano.shape(None, Tensor::zeros([1, 10], &device));
    let mut rest = rest_hand();
    let at_rest =
        values(mano.forward(Tensor::from_data(TensorData::new(rest.clone(), [1, HAND]), &device), &shaped).vertices);
    for k in 0..3 {
        rest[k] = (o[k] - (0..778).map(|i| at_rest[i * 3 + k]).sum::<f64>() / 778.0) as f32;
    }
    // the right hand there, the left one a metre away (it holds nothing, and still counts
    // in the mean over hands)
    let mut away = rest.clone();
    away[0] += 1.0;
    let z: Vec<f32> = [away.clone(), rest.clone()].concat();
    let mut mapper = ConstantOutput { path: Vec::new(), z, mapped: Vec::new() };
    let model = DenoiserConfig::new(TARGET, stage.condition_width())
        .with_latent(32)
        .with_layers(1)
        .with_heads(2)
        .with_feed_forward(64)
        .with_dropout(0.0)
        .init(&device)
        .unwrap()
        .map(&mut mapper);
    assert_eq!(mapper.mapped.len(), 2, "the output layer's weight and bias: {:?}", mapper.mapped);
    let schedule = Schedule::cosine(DIFFUSION_STEPS);
    let penetration = |step: u64| {
        let (_, terms) = <Stage2 as train::run::Stage>::loss(
            &stage,
            &model,
            &w,
            &data,
            &schedule,
            &[500],
            None,
            step,
            &[step],
            &config,
            &device,
        );
        scalar(terms[5].clone())
    };
    assert_eq!(penetration(9), 0.0, "before pen_start the term is not computed");
    let from = penetration(10);
    assert!(from > 0.0, "from pen_start on, object points inside the hands count: {from}");
    assert_eq!(penetration(1000), from);
    // its value, computed here: per frame and present hand, the mean over the surface
    // points inside the hand of their distance to the nearest hand vertex (brute force),
    // then the sum over hands over the number of present hands
    use train::eval::solid::Closure;
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    let batch = stage.batch(&w, &stage2::contexts(&data, &w), &device);
    let Values::Bool(present) = &w[0].columns["hand_present"].1 else { panic!() };
    let (mut sum, mut hands, mut holding) = (0.0f64, 0usize, 0usize);
    for s in 0..2 {
        let closure = Closure::new(778, if s == 0 { &models.left.faces } else { &models.right.faces }).unwrap();
        let side = if s == 0 { &away } else { &rest };
        let z = Tensor::<2>::from_data(TensorData::new(side.repeat(120), [120, HAND]), &device);
        let posed = values(stage.mano()[s].forward(z, &batch.shaped[s]).vertices);
        for f in (0..120).filter(|&f| w[0].valid[f] && present[2 * f + s]) {
            hands += 1;
            let hand: Vec<[f64; 3]> = (0..778).map(|i| std::array::from_fn(|k| posed[(f * 778 + i) * 3 + k])).collect();
            let angle = f64::from(f32s(&w[0], "articulation")[f]);
            let points = stage.surface(&entry.dataset, &entry.object, angle).unwrap();
            let depths: Vec<f64> = stage2::inside_points(&hand, &closure, &points)
                .iter()
                .zip(&points)
                .filter(|(i, _)| i.is_some())
                .map(|(_, p)| {
                    hand.iter()
                        .map(|v| (Vector3::from(*v) - Vector3::from(*p)).norm_squared())
                        .fold(f64::INFINITY, f64::min)
                })
                .map(|d2| (d2 + 1e-12).sqrt())
                .collect();
            if !depths.is_empty() {
                holding += 1;
                sum += depths.iter().sum::<f64>() / depths.len() as f64;
            }
        }
    }
    let want = sum / hands as f64;
    println!("{holding} of {hands} hands hold surface points; the term {from} vs {want} computed here");
    assert!(holding > 0 && holding < hands, "some hands and not all");
    assert!((from - want).abs() <= 1e-5 * want, "{from} vs {want}");
}

#[test]
fn a_fingertip_sunk_between_the_bps_points_is_penetration_on_the_dense_surface() {
    let _device = common::device_lock();
    use train::eval::solid::Closure;
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let stage = <Stage2 as train::run::Stage>::open(&data, &TrainConfig::default(), &device).unwrap();
    let models = hand_model_of(&data, &TrainConfig::default()).unwrap();
    let closure = Closure::new(778, &models.right.faces).unwrap();
    let w = windows(&data, &[("arctic/s01/box_use", 0)]);
    let entry = &data.sequences[w[0].at.sequence];
    // a frame whose right hand touches the box
    let contact = f32s(&w[0], "contact");
    let f = (0..120)
        .find(|&f| w[0].valid[f] && contact[(2 * f + 1) * 512..(2 * f + 2) * 512].iter().any(|&c| c > 0.9))
        .unwrap();
    let hand = posed_f64(&data, &w[0], &models.right, f, 1);
    let angle = f64::from(f32s(&w[0], "articulation")[f]);
    let dense = stage.surface(&entry.dataset, &entry.object, angle).unwrap();
    assert_eq!(dense.len(), 2048);
    let bps: Vec<[f64; 3]> = (0..512).map(|q| object_point(&data, &w[0], f, q).into()).collect();
    // the index fingertip's inside (the centroid of the vertices within 8 mm of its tip
    // vertex) put on a surface point far from every BPS point: the hand moved rigidly
    let tip = Vector3::from(hand[SMPLX_FINGERTIPS[1]]);
    let ball: Vec<Vector3<f64>> = hand.iter().map(|p| Vector3::from(*p)).filter(|p| (p - tip).norm() < 0.008).collect();
    let inner = ball.iter().sum::<Vector3<f64>>() / ball.len() as f64;
    assert!(stage2::inside_points(&hand, &closure, &[inner.into()])[0].is_some(), "inside the fingertip");
    let inside = |h: &[[f64; 3]], points: &[[f64; 3]]| {
        stage2::inside_points(h, &closure, points).iter().filter(|i| i.is_some()).count()
    };
    let gap =
        |p: &[f64; 3]| bps.iter().map(|b| (Vector3::from(*b) - Vector3::from(*p)).norm()).fold(f64::INFINITY, f64::min);
    let mut candidates: Vec<&[f64; 3]> = dense.iter().filter(|p| gap(p) > 0.015).collect();
    candidates.sort_by(|a, b| gap(b).total_cmp(&gap(a)));
    let sunk = candidates
        .iter()
        .map(|p| {
            let shift = Vector3::from(**p) - inner;
            hand.iter().map(|v| (Vector3::from(*v) + shift).into()).collect::<Vec<[f64; 3]>>()
        })
        .find(|h| inside(h, &dense) > 0 && inside(h, &bps) == 0)
        .expect("a surface point more than 1.5 cm from the BPS points that the fingertip can hold alone");
    let (on_dense, on_bps) = (inside(&sunk, &dense), inside(&sunk, &bps));
    println!(
        "{} candidates; sunk: {on_dense} of 2048 surface points inside, {on_bps} of the 512 BPS points",
        candidates.len()
    );
    // the term: positive on the dense surface, 0 on the BPS points
    let vertices = Tensor::<3>::from_data(
        TensorData::new(sunk.iter().flatten().map(|&x| x as f32).collect::<Vec<f32>>(), [1, 778, 3]),
        &device,
    );
    let mask = Tensor::<1>::ones([1], &device);
    let (depth, hands) = stage.penetration(&vertices, &|_| dense.clone(), &mask, 1);
    assert!(scalar(depth) > 0.0 && hands == 1);
    let (depth, hands) = stage.penetration(&vertices, &|_| bps.clone(), &mask, 1);
    assert_eq!((scalar(depth), hands), (0.0, 0));
}
