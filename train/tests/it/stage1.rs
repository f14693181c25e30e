//! Stage 1 on windows of the embedded sample: the loss ignores padded frames, absent hands
//! and (for the embedding term) points with C ≤ 0.5; the denoiser's outputs on valid frames
//! do not depend on padded ones; and a tiny model overfits one sequence.

use crate::common;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use common::prepared;
use std::sync::Arc;
use train::data::{self, PrepData, Values, Window};
use train::learn::diffusion::{DIFFUSION_STEPS, Schedule};
use train::learn::model::DenoiserConfig;
use train::learn::stage1::{self, COLUMNS, CONDITION, Stage1, Stage1Weights};

fn windows(data: &Arc<PrepData>, picks: &[(&str, usize)]) -> Vec<Window> {
    common::windows_of(data, picks, 120, &COLUMNS)
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_data().try_to_vec::<f32>().unwrap()[0])
}

fn tiny(stage: &Stage1) -> DenoiserConfig {
    DenoiserConfig::new(stage.target_width(), CONDITION)
        .with_latent(32)
        .with_layers(1)
        .with_heads(2)
        .with_feed_forward(64)
        .with_dropout(0.0)
}

#[test]
fn padding_and_absent_hands_change_nothing_and_the_embedding_term_ignores_weak_contact() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    device.seed(1);
    let stage = Stage1::new(&data.embedding, data.embedding_dim, &device);
    // a GRAB clip (50 frames: 70 padded) and an HOI4D one (no left hand)
    let w = windows(&data, &[("grab/s1/cylinder", 0), ("hoi4d/", 0)]);
    let batch = stage.batch(&w, &device);
    let (b, l, width) = (2, 120, stage.target_width());
    assert!(batch.points > 0.0 && batch.touches > 0.0 && batch.touches < batch.points);
    let weights = Stage1Weights::new();
    let x0_hat = Tensor::<3>::random([b, l, width], Distribution::Normal(0.0, 1.0), &device);
    let base = stage.loss(x0_hat.clone(), &batch, &weights);
    // values on padded frames (GRAB window, frames 50..) and on the absent left hand (HOI4D)
    let mut noise = vec![0f32; b * l * width];
    let valid_frames = w[0].valid.iter().filter(|v| **v).count();
    for f in valid_frames..l {
        for v in 0..width {
            noise[f * width + v] = 7.0;
        }
    }
    for f in 0..l {
        for q in 0..512 {
            noise[(l + f) * width + q] = -5.0; // left-hand logits
            for d in 0..data.embedding_dim {
                noise[(l + f) * width + 1024 + q * data.embedding_dim + d] = 3.0; // left-hand Ê
            }
        }
    }
    let shifted = x0_hat.clone() + Tensor::from_data(TensorData::new(noise, [b, l, width]), &device);
    let moved = stage.loss(shifted, &batch, &weights);
    assert_eq!(scalar(base.total.clone()), scalar(moved.total), "padded frames and absent hands add nothing");
    // Ê at points with C <= 0.5 is ignored, at points with C > 0.5 it counts
    let contact = batch.contact.clone().into_data().try_to_vec::<f32>().unwrap();
    let (mut weak, mut strong) = (vec![0f32; b * l * width], vec![0f32; b * l * width]);
    for (i, &c) in contact.iter().enumerate() {
        let (row, q) = (i / 1024, i % 1024);
        let target = if c > 0.5 { &mut strong } else { &mut weak };
        for d in 0..data.embedding_dim {
            target[row * width + 1024 + q * data.embedding_dim + d] = 0.5;
        }
    }
    let with = |delta: Vec<f32>| {
        stage.loss(x0_hat.clone() + Tensor::from_data(TensorData::new(delta, [b, l, width]), &device), &batch, &weights)
    };
    assert_eq!(scalar(with(weak).embedding), scalar(base.embedding.clone()));
    assert_ne!(scalar(with(strong).embedding), scalar(base.embedding));

    // the denoiser: valid frames' outputs do not depend on padded frames' inputs
    let model = tiny(&stage).init(&device).unwrap();
    let x = Tensor::<3>::random([b, l, width], Distribution::Normal(0.0, 1.0), &device);
    let pad = Tensor::<3>::from_data(
        TensorData::new(
            (0..b * l * width).map(|i| if i < l * width && i / width >= valid_frames { 9.0f32 } else { 0.0 }).collect(),
            [b, l, width],
        ),
        &device,
    );
    let cond_pad = Tensor::<3>::from_data(
        TensorData::new(
            (0..b * l * CONDITION)
                .map(|i| if i < l * CONDITION && i / CONDITION >= valid_frames { -4.0f32 } else { 0.0 })
                .collect(),
            [b, l, CONDITION],
        ),
        &device,
    );
    let t = [500, 20];
    let out = |x: Tensor<3>, c: Tensor<3>| {
        model.forward(x, &t, c, batch.valid.clone()).into_data().try_to_vec::<f32>().unwrap()
    };
    let a = out(x.clone(), batch.condition.clone());
    let c = out(x + pad, batch.condition.clone() + cond_pad);
    for f in 0..valid_frames {
        for v in 0..width {
            let i = f * width + v;
            assert!((a[i] - c[i]).abs() <= 1e-5, "frame {f}: {} vs {}", a[i], c[i]);
        }
    }
    assert_eq!(a[l * width..], c[l * width..], "the other sample is untouched");
}

#[test]
fn the_loss_is_the_masked_bce_and_embedding_error_over_their_own_counts_as_computed_here() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    device.seed(11);
    let (dim, embedding) = (data.embedding_dim, &data.embedding);
    let stage = Stage1::new(embedding, dim, &device);
    // a GRAB clip (70 of 120 frames padded) and an HOI4D one (no left hand)
    let w = windows(&data, &[("grab/s1/cylinder", 0), ("hoi4d/", 0)]);
    let batch = stage.batch(&w, &device);
    let (b, l, width) = (2, 120, stage.target_width());
    let x0_hat = Tensor::<3>::random([b, l, width], Distribution::Normal(0.0, 2.0), &device);
    let predicted: Vec<f64> =
        x0_hat.clone().into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect();
    let weights = Stage1Weights::new().with_contact(0.3).with_embedding(2.5);
    let loss = stage.loss(x0_hat, &batch, &weights);
    // by hand, from the windows' own columns: −(C ln σ(ℓ) + (1 − C) ln(1 − σ(ℓ))) over the
    // points of valid frames and present hands; ‖Ê − E[nearest_vertex]‖² over those with C > 0.5
    let (mut bce, mut points, mut squared, mut touches) = (0.0f64, 0usize, 0.0f64, 0usize);
    let ln_sigmoid = |x: f64| -(1.0 + (-x).exp()).ln();
    for (s, win) in w.iter().enumerate() {
        let Values::F32(contact) = &win.columns["contact"].1 else { panic!() };
        let Values::U16(nearest) = &win.columns["nearest_vertex"].1 else { panic!() };
        let Values::Bool(present) = &win.columns["hand_present"].1 else { panic!() };
        for f in (0..l).filter(|&f| win.valid[f]) {
            for q in (0..1024).filter(|q| present[2 * f + q / 512]) {
                let row = (s * l + f) * width;
                let (logit, c) = (predicted[row + q], f64::from(contact[f * 1024 + q]));
                bce -= c * ln_sigmoid(logit) + (1.0 - c) * ln_sigmoid(-logit);
                points += 1;
                if c > 0.5 {
                    let id = nearest[f * 1024 + q] as usize;
                    for k in 0..dim {
                        let e = f64::from(embedding[id * dim + k]);
                        squared += (predicted[row + 1024 + q * dim + k] - e).powi(2);
                    }
                    touches += 1;
                }
            }
        }
    }
    assert_eq!((batch.points, batch.touches), (points as f64, touches as f64));
    assert!(touches > 0 && touches < points);
    let (contact, embedding_term) = (bce / points as f64, squared / touches as f64);
    let close = |got: f64, want: f64, what: &str| {
        assert!((got - want).abs() <= 1e-5 * want.abs(), "{what}: {got} vs {want} computed here");
    };
    close(scalar(loss.contact), contact, "BCE");
    close(scalar(loss.embedding), embedding_term, "embedding term");
    close(scalar(loss.total), 0.3 * contact + 2.5 * embedding_term, "λ-weighted total");
}

#[test]
fn impossible_sizes_are_refused() {
    let config = DenoiserConfig::new(10, 4).with_latent(30).with_heads(4);
    assert!(config.validate().unwrap_err().contains("does not divide"));
    assert!(DenoiserConfig::new(0, 4).validate().unwrap_err().contains("input"));
}

#[test]
fn a_tiny_model_overfits_one_sequence() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex().autodiff();
    device.seed(3);
    let stage = Stage1::new(&data.embedding, data.embedding_dim, &device);
    let w = windows(&data, &[("arctic/s01/box_use", 0)]);
    let batch = stage.batch(&w, &device);
    let schedule = Schedule::cosine(DIFFUSION_STEPS);
    let mut model = tiny(&stage).init(&device).unwrap();
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    // both terms at weight 1 (the embedding term then dominates the start, so the tenfold
    // drop measures the fit of E_map as much as of C)
    let weights = Stage1Weights::new().with_embedding(1.0);
    let [b, l, width] = batch.x0.dims();
    let mut losses = Vec::new();
    for step in 0..200u64 {
        let mut rng = data::counter_rng(&[3, step]);
        let t: Vec<usize> = (0..b).map(|_| data::uniform(&mut rng, DIFFUSION_STEPS - 1)).collect();
        let noise = Tensor::<3>::random([b, l, width], Distribution::Normal(0.0, 1.0), &device);
        let loss = stage1::training_loss(&model, &stage, &batch, &schedule, &t, noise, &[3, step], &weights);
        losses.push(scalar(loss.total.clone()));
        let grads = GradientsParams::from_grads(loss.total.backward(), &model);
        model = optimizer.step(2e-3, model, grads);
    }
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    println!("stage-1 loss: first 10 steps {first:.4}, last 10 {last:.4} ({:.1}x)", first / last);
    assert!(first / last >= 10.0, "loss {first} → {last}");
    assert!(model.num_params() > 0);
}

#[test]
fn e_map_is_gated_by_contact_in_the_target_and_in_the_sampled_x0() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex();
    let (dim, embedding) = (data.embedding_dim, &data.embedding);
    let stage = Stage1::new(embedding, dim, &device);
    let w = windows(&data, &[("arctic/s01/box_use", 0), ("hoi4d/", 0)]);
    let batch = stage.batch(&w, &device);
    let (l, width) = (120, stage.target_width());
    let x0: Vec<f32> = batch.x0.clone().into_data().try_to_vec().unwrap();
    let (mut touching, mut gated) = (0, 0);
    for (s, win) in w.iter().enumerate() {
        let Values::F32(contact) = &win.columns["contact"].1 else { panic!() };
        let Values::U16(nearest) = &win.columns["nearest_vertex"].1 else { panic!() };
        let Values::Bool(present) = &win.columns["hand_present"].1 else { panic!() };
        for f in 0..l {
            for q in 0..1024 {
                let e = &x0[(s * l + f) * width + 1024 + q * dim..][..dim];
                let used = win.valid[f] && present[2 * f + q / 512];
                if used && contact[f * 1024 + q] > 0.5 {
                    touching += 1;
                    let id = nearest[f * 1024 + q] as usize;
                    assert_eq!(e, &embedding[id * dim..(id + 1) * dim], "E[nearest_vertex] in contact");
                } else {
                    gated += 1;
                    assert!(e.iter().all(|x| *x == 0.0), "sample {s} frame {f} point {q}: gated");
                }
            }
        }
    }
    assert!(touching > 0 && gated > 0);
    // the sampler's x̂0: C = σ(ℓ), E kept where σ(ℓ) > 0.5 (ℓ > 0) and zeroed elsewhere
    // logits 1.5, −1.5 and 0 (σ = ½ exactly: gated, as C ≤ 0.5 is)
    let logit = |q: usize| [1.5f32, -1.5, 0.0][q % 3];
    let raw: Vec<f32> = (0..width).map(|i| if i < 1024 { logit(i) } else { 0.25 }).collect();
    let sampled: Vec<f32> = stage
        .to_sample(Tensor::<3>::from_data(TensorData::new(raw, [1, 1, width]), &device))
        .into_data()
        .try_to_vec()
        .unwrap();
    for q in 0..1024 {
        let sigma = 1.0 / (1.0 + (-f64::from(logit(q))).exp());
        assert!((f64::from(sampled[q]) - sigma).abs() < 1e-6);
        let want = if q % 3 == 0 { 0.25 } else { 0.0 };
        assert!(sampled[1024 + q * dim..1024 + (q + 1) * dim].iter().all(|x| *x == want), "point {q}");
    }
}

/// A batch split into fixed parts (`train::run::Stage::split`) computes the whole batch's
/// loss: each part's terms over the whole batch's point and contact counts, its diffusion
/// noise the whole batch's at its windows, so that with dropout off the parts' totals and
/// terms add up to the whole's (to float rounding), and their gradients to its gradient.
/// Three windows of different clips in parts of one and two.
#[test]
fn the_parts_of_a_split_batch_add_up_to_the_whole_batch_and_its_gradient() {
    let _device = common::device_lock();
    use train::run::{Stage, TrainConfig};
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = Device::flex().autodiff();
    device.seed(3);
    let stage = Stage1::new(&data.embedding, data.embedding_dim, &device);
    let model = tiny(&stage).init(&device).unwrap();
    model.materialise();
    let copy = model.clone().fork(&device);
    let w = windows(&data, &[("grab/s1/cylinder", 0), ("hoi4d/", 0), ("arctic/", 0)]);
    let schedule = Schedule::cosine(DIFFUSION_STEPS);
    let config = TrainConfig::default();
    let (t, key) = (vec![10, 400, 900], [7u64, 1]);
    let (whole, whole_terms) = Stage::loss(&stage, &model, &w, &data, &schedule, &t, None, 1, &key, &config, &device);
    // both parts have points in contact (a part without would hide per-part touch counts)
    assert!(stage.batch(&w[..1], &device).touches > 0.0 && stage.batch(&w[1..], &device).touches > 0.0);
    let parts = stage.split(&w, &t, &key, &config, &device, 2).expect("stage 1 splits");
    assert_eq!(parts.len(), 2);
    let losses: Vec<_> = parts.iter().map(|p| stage.part_loss(&model, p, &schedule)).collect();
    assert_eq!(
        scalar(stage.part_loss(&copy, &parts[1], &schedule).0),
        scalar(losses[1].0.clone()),
        "a forked copy computes as the model"
    );
    let sum = |k: Option<usize>| {
        losses.iter().map(|(total, terms)| scalar(k.map_or(total.clone(), |k| terms[k].clone()))).sum::<f64>()
    };
    let close =
        |a: f64, b: f64, what: &str| assert!((a - b).abs() <= 1e-5 * a.abs().max(1e-6), "{what}: whole {a}, parts {b}");
    close(scalar(whole.clone()), sum(None), "total");
    for (k, term) in whole_terms.iter().enumerate() {
        assert!(scalar(term.clone()) > 0.0);
        close(scalar(term.clone()), sum(Some(k)), &format!("term {k}"));
    }
    // the gradients: the whole's against the parts' added
    let grads = GradientsParams::from_grads(whole.backward(), &model);
    let mut acc = burn::optim::GradientsAccumulator::<train::learn::model::Denoiser>::new();
    for (total, _) in losses {
        acc.accumulate(&model, GradientsParams::from_grads(total.backward(), &model));
    }
    let added = acc.grads();
    // every parameter's gradient, the whole's against the parts' added
    struct Compare<'a> {
        whole: &'a GradientsParams,
        added: &'a GradientsParams,
        worst: f32,
        scale: f32,
        params: usize,
    }
    impl burn::module::ModuleVisitor for Compare<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let values = |g: &GradientsParams| g.get::<D>(param.id).map(|t| t.into_data().try_to_vec::<f32>().unwrap());
            if let (Some(a), Some(b)) = (values(self.whole), values(self.added)) {
                self.params += 1;
                self.scale = a.iter().fold(self.scale, |m, v| m.max(v.abs()));
                self.worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(self.worst, f32::max);
            }
        }
    }
    let mut compare = Compare { whole: &grads, added: &added, worst: 0.0, scale: 0.0, params: 0 };
    model.visit(&mut compare);
    assert!(compare.params > 10 && compare.scale > 0.0, "{} parameters compared", compare.params);
    assert!(
        compare.worst <= 1e-4 * compare.scale,
        "gradients: largest difference {} of {}",
        compare.worst,
        compare.scale
    );
}

/// `motion_scale`: the network's condition is the standardised ψ with its motion values
/// (after the 3·512 BPS offsets: ω, v, α) times the scale, the BPS offsets untouched; 1
/// leaves it as standardised (here the identity standardisation of a fresh stage).
#[test]
fn the_motion_scale_multiplies_only_the_motion_values_of_psi() {
    let _device = common::device_lock();
    let device = Device::flex();
    let embedding = vec![0.5f32; 778 * 2];
    let values: Vec<f32> = (0..2 * CONDITION).map(|k| (k % 97) as f32 - 48.0).collect();
    let psi = || Tensor::<3>::from_data(TensorData::new(values.clone(), [1, 2, CONDITION]), &device);
    let read = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    let plain = Stage1::new(&embedding, 2, &device);
    assert_eq!(read(plain.network_condition(psi())), values);
    let scaled = Stage1::new(&embedding, 2, &device).with_motion_scale(4.0);
    let out = read(scaled.network_condition(psi()));
    for (k, (&o, &v)) in out.iter().zip(&values).enumerate() {
        let expected = if k % CONDITION < 3 * 512 { v } else { 4.0 * v };
        assert_eq!(o, expected, "value {k}");
    }
}
