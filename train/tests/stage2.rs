//! Stage 2 on windows of the embedded sample and on hand-made scenes: the stored hands
//! rebuild the vertices prep labelled (GRAB templates included), the residual of the true
//! hands equals `w_i (h_i − o_{j*})` computed here from the Parquet columns with
//! `pipeline::hand` (f64), the penetration, attraction and consistency terms behave as
//! their definitions say, absent hands add nothing, the masking rates are right, and a
//! tiny model overfits one sequence.

mod common;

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
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex().autodiff();
    let stage = open(&data, Stage2Config::default(), &device);
    let mano: &Mano = &stage.mano()[1];
    let shaped = mano.shape(None, Tensor::zeros([1, 10], &device));
    // the rest hand (identity rotations): the palm's centroid
    let mut rest = vec![0f32; HAND];
    for j in 0..16 {
        rest[3 + 6 * j] = 1.0;
        rest[3 + 6 * j + 4] = 1.0;
    }
    let rest_vertices =
        values(mano.forward(Tensor::from_data(TensorData::new(rest.clone(), [1, HAND]), &device), &shaped).vertices);
    let centroid: [f64; 3] = std::array::from_fn(|k| (0..778).map(|i| rest_vertices[i * 3 + k]).sum::<f64>() / 778.0);
    let mask = Tensor::<1>::ones([1], &device);
    let pen = |hand: &[f32], center: [f64; 3], half: f64| {
        let input = Tensor::<2>::from_data(TensorData::new(hand.to_vec(), [1, HAND]), &device).require_grad();
        let vertices = mano.forward(input.clone(), &shaped).vertices;
        let objects = Tensor::<2>::from_data(TensorData::new(grid(center, half), [512, 3]), &device);
        let (sum, count) = stage.penetration(&vertices, &objects, &mask, 1);
        let loss = sum / count.clone().clamp_min(1.0);
        (loss, count, input)
    };
    // far away: nothing inside
    let (loss, count, _) = pen(&rest, [centroid[0] + 1.0, centroid[1], centroid[2]], 0.02);
    assert_eq!((scalar(loss), scalar(count)), (0.0, 0.0));
    // a box through the hand's middle: points inside the hand, a positive loss
    let (loss, count, input) = pen(&rest, centroid, 0.03);
    let (before, inside) = (scalar(loss.clone()), scalar(count));
    assert!(before > 0.0 && inside > 0.0, "loss {before}, {inside} points inside");
    let gradient = values(input.grad(&loss.backward()).unwrap());
    let stepped: Vec<f32> = rest.iter().zip(&gradient).map(|(x, g)| x - 0.05 * *g as f32).collect();
    let (after, _, _) = pen(&stepped, centroid, 0.03);
    let after = scalar(after);
    assert!(after < before, "one gradient step: {before} → {after}");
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
