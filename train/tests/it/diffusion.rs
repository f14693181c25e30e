//! The diffusion against an independent numpy script of MDM's formulas
//! (`scripts/diffusion_reference.py`), and the sampling loop against oracle denoisers.

use crate::common;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use serde_json::Value as Json;
use train::learn::diffusion::{DIFFUSION_STEPS, Schedule, Update};

fn reference() -> Json {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/diffusion_reference.json");
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn floats(v: &Json) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn assert_relative(got: &[f64], want: &[f64], tolerance: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let scale = w.abs().max(1e-300);
        assert!((g - w).abs() / scale <= tolerance, "{what}[{i}]: {g} vs numpy's {w}");
    }
}

fn check_schedule(s: &Schedule, want: &Json, what: &str) {
    let fields: [(&str, &Vec<f64>); 9] = [
        ("betas", &s.betas),
        ("alphas_cumprod", &s.alphas_cumprod),
        ("alphas_cumprod_prev", &s.alphas_cumprod_prev),
        ("sqrt_alphas_cumprod", &s.sqrt_alphas_cumprod),
        ("sqrt_one_minus_alphas_cumprod", &s.sqrt_one_minus_alphas_cumprod),
        ("posterior_variance", &s.posterior_variance),
        ("posterior_log_variance_clipped", &s.posterior_log_variance_clipped),
        ("posterior_mean_coef1", &s.posterior_mean_coef1),
        ("posterior_mean_coef2", &s.posterior_mean_coef2),
    ];
    for (name, got) in fields {
        assert_relative(got, &floats(&want[name]), 1e-12, &format!("{what}.{name}"));
    }
}

#[test]
fn schedule_and_posterior_equal_numpy() {
    let r = reference();
    let base = Schedule::cosine(DIFFUSION_STEPS);
    check_schedule(&base, &r["full"], "T=1000");
    for k in ["50", "100"] {
        let want = &r["respaced"][k];
        let s = base.respaced(k.parse().unwrap()).unwrap();
        let steps: Vec<usize> =
            want["timesteps"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(s.timesteps, steps, "K={k}: the kept steps");
        check_schedule(&s, want, &format!("K={k}"));
    }
    // respacing to every step changes nothing
    let same = base.respaced(1000).unwrap();
    assert_eq!(same.timesteps, (0..1000).collect::<Vec<_>>());
    assert_relative(&same.betas, &floats(&r["respaced"]["1000"]["betas"]), 1e-12, "K=1000");
    assert!(base.respaced(0).is_err() && base.respaced(1001).is_err());
}

fn tensor2(rows: &[Vec<f64>], device: &Device) -> Tensor<2> {
    let data: Vec<f32> = rows.iter().flatten().map(|&v| v as f32).collect();
    Tensor::from_data(TensorData::new(data, [rows.len(), rows[0].len()]), device)
}

fn values(t: Tensor<2>) -> Vec<f64> {
    t.into_data().try_to_vec::<f32>().unwrap().into_iter().map(f64::from).collect()
}

#[test]
fn q_sample_equals_numpy() {
    let _device = common::device_lock();
    let r = reference();
    let device = Device::flex();
    let rows = |k: &str| -> Vec<Vec<f64>> { r["q_sample"][k].as_array().unwrap().iter().map(floats).collect() };
    let t: Vec<usize> = r["q_sample"]["t"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let x_t =
        Schedule::cosine(DIFFUSION_STEPS).q_sample(tensor2(&rows("x0"), &device), &t, tensor2(&rows("noise"), &device));
    let want: Vec<f64> = rows("x_t").into_iter().flatten().collect();
    for (g, w) in values(x_t).iter().zip(&want) {
        assert!((g - w).abs() < 1e-6, "{g} vs {w}");
    }
}

/// DDIM's chain over the schedule respaced to 10 steps, step by step, against numpy's
/// literal transcription of MDM's `ddim_sample` (ε from x̂0, σ from η), with the denoiser
/// x̂0 = 0.5 x_t + 0.001 t and fixed noise, for η = 0, 0.5 and 1; η = 0 never asks for noise.
#[test]
fn ddim_steps_equal_numpy_for_every_eta() {
    let _device = common::device_lock();
    let r = &reference()["ddim"];
    let device = Device::flex();
    let k = r["steps"].as_u64().unwrap() as usize;
    let s = Schedule::cosine(DIFFUSION_STEPS).respaced(k).unwrap();
    let kept: Vec<usize> = r["timesteps"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    assert_eq!(s.timesteps, kept);
    let rows = |v: &Json| -> Vec<Vec<f64>> { v.as_array().unwrap().iter().map(floats).collect() };
    let noise: Vec<Vec<Vec<f64>>> = r["noise"].as_array().unwrap().iter().map(rows).collect();
    for eta in [0.0, 0.5, 1.0] {
        let want: Vec<Vec<Vec<f64>>> = r["chains"][format!("{eta:?}")].as_array().unwrap().iter().map(rows).collect();
        let mut x = tensor2(&rows(&r["x_T"]), &device);
        let mut drawn = 0;
        for (n, step) in (0..k).rev().enumerate() {
            let x0_hat = x.clone() * 0.5 + 0.001 * s.timesteps[step] as f32;
            x = s.step(Update::Ddim { eta }, x0_hat, x, step, || {
                drawn += 1;
                tensor2(&noise[step], &device)
            });
            let w: Vec<f64> = want[n].iter().flatten().copied().collect();
            for (g, w) in values(x.clone()).iter().zip(&w) {
                assert!((g - w).abs() < 2e-6 * w.abs().max(1.0), "eta {eta}, step {step}: {g} vs numpy's {w}");
            }
        }
        assert_eq!(drawn, if eta == 0.0 { 0 } else { k - 1 }, "eta {eta}: noise drawn at every step but the last");
    }
    // η = 1 is DDPM's posterior variance (σ² = β̃) at every step but the last, where σ = 0
    for step in 1..k {
        let (_, _, sigma) = s.ddim_coefficients(step, 1.0);
        assert!((sigma * sigma / s.posterior_variance[step] - 1.0).abs() < 1e-9, "step {step}");
    }
    assert_eq!(s.ddim_coefficients(0, 1.0).2, 0.0);
}

/// The sampler with an oracle that returns the true x0 ends at x0: at k = 0 the posterior
/// mean is x̂0 exactly (coef1 = 1, coef2 = 0) and no noise is added.
#[test]
fn an_oracle_denoiser_ends_at_x0_with_and_without_respacing() {
    let _device = common::device_lock();
    let device = Device::flex();
    device.seed(11);
    let x0 = Tensor::<2>::random([8, 5], Distribution::Normal(0.0, 1.0), &device);
    for steps in [1000, 50] {
        let s = Schedule::cosine(DIFFUSION_STEPS).respaced(steps).unwrap();
        assert!((s.posterior_mean_coef1[0] - 1.0).abs() < 1e-12 && s.posterior_mean_coef2[0].abs() < 1e-12);
        let start = Tensor::<2>::random([8, 5], Distribution::Normal(0.0, 1.0), &device);
        let mut calls = Vec::new();
        let out = s.sample(
            start,
            |_, t| {
                calls.push(t);
                x0.clone()
            },
            |_| Tensor::random([8, 5], Distribution::Normal(0.0, 1.0), &device),
        );
        assert_eq!(calls.len(), steps);
        assert_eq!((calls[0], *calls.last().unwrap()), (999, 0), "the network sees the base steps");
        for (g, w) in values(out).iter().zip(values(x0.clone())) {
            assert!((g - w).abs() < 1e-5, "K={steps}: {g} vs {w}");
        }
    }
}

/// An ideal denoiser for Gaussian data N(μ, s²): E[x0 | x_t] = μ + √ᾱ s² / (ᾱ s² + 1 − ᾱ) ·
/// (x_t − √ᾱ μ). Ancestral sampling with it draws from the data distribution (spread s);
/// feeding x̂0 back as the next x_t (the public re-implementation's sampler) collapses onto
/// the mean, so it fails the spread check that the posterior sampler passes.
#[test]
fn ancestral_sampling_keeps_the_spread_that_feeding_x0_back_loses() {
    let _device = common::device_lock();
    let device = Device::flex();
    device.seed(5);
    let (mu, spread, n) = (0.7f64, 0.5f64, 4000usize);
    let base = Schedule::cosine(DIFFUSION_STEPS);
    let ideal = |x: Tensor<2>, t: usize| {
        let a = base.alphas_cumprod[t];
        let gain = a.sqrt() * spread * spread / (a * spread * spread + 1.0 - a);
        (x - a.sqrt() * mu) * gain + mu
    };
    let stats = |v: Vec<f64>| {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        (mean, (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt())
    };
    for steps in [1000, 100] {
        let s = base.respaced(steps).unwrap();
        let start = || Tensor::<2>::random([n, 1], Distribution::Normal(0.0, 1.0), &device);
        let out = s.sample(start(), ideal, |_| Tensor::random([n, 1], Distribution::Normal(0.0, 1.0), &device));
        let (mean, std) = stats(values(out));
        assert!((mean - mu).abs() < 0.05 && (std - spread).abs() < 0.1 * spread, "K={steps}: mean {mean}, std {std}");
        // the wrong sampler: x_{t-1} = x̂0
        let mut x = start();
        for k in (0..s.len()).rev() {
            x = ideal(x, s.timesteps[k]);
        }
        let (_, collapsed) = stats(values(x));
        println!("K={steps}: ancestral mean {mean:.4} std {std:.4}; fed back std {collapsed:.4}");
        assert!(collapsed < 0.5 * spread, "K={steps}: feeding x̂0 back keeps std {collapsed}");
    }
    // DDIM (η = 0) with this denoiser is an affine map x_0 = A x_T + B, worked out here in f64
    // from the ε form: the samples' mean and spread must be B and |A| (x_T ~ N(0, 1)), and A
    // tends to s as K grows (the probability-flow ODE carries N(0, 1) onto N(μ, s²)); at
    // few steps DDIM's A falls short of s: the figures say by how much
    let mut shortfall = Vec::new();
    for steps in [100, 50, 20, 10, 5] {
        let s = base.respaced(steps).unwrap();
        let (mut a, mut b) = (1.0f64, 0.0f64);
        for k in (0..s.len()).rev() {
            let (ac, prev) = (s.alphas_cumprod[k], s.alphas_cumprod_prev[k]);
            let t = s.timesteps[k];
            let at = base.alphas_cumprod[t];
            let gain = at.sqrt() * spread * spread / (at * spread * spread + 1.0 - at);
            // x̂0 = gain x + (μ − gain √ᾱ μ); ε̂ = (x − √ᾱ x̂0)/√(1−ᾱ); x' = √ᾱ_prev x̂0 + √(1−ᾱ_prev) ε̂
            let (x0a, x0b) = (gain * a, gain * b + mu - gain * at.sqrt() * mu);
            let (ea, eb) = ((a - ac.sqrt() * x0a) / (1.0 - ac).sqrt(), (b - ac.sqrt() * x0b) / (1.0 - ac).sqrt());
            (a, b) = (prev.sqrt() * x0a + (1.0 - prev).sqrt() * ea, prev.sqrt() * x0b + (1.0 - prev).sqrt() * eb);
        }
        let start = Tensor::<2>::random([n, 1], Distribution::Normal(0.0, 1.0), &device);
        let out = s.sample_with(Update::Ddim { eta: 0.0 }, start.clone(), ideal, |_| unreachable!("η = 0"));
        let (x_t, x_0) = (values(start), values(out));
        let worst = x_t.iter().zip(&x_0).map(|(x, y)| (a * x + b - y).abs()).fold(0.0, f64::max);
        let (mean, std) = stats(x_0);
        println!("DDIM K={steps}: mean {mean:.4} std {std:.4}; affine map A {a:.4} B {b:.4}; worst {worst:.2e}");
        assert!(worst < 1e-4, "DDIM K={steps}: each sample is A x_T + B to {worst}");
        shortfall.push((steps, 1.0 - a / spread));
    }
    assert!(shortfall[0].1.abs() < 0.03 && shortfall[1].1.abs() < 0.05, "K = 100, 50 keep the spread: {shortfall:?}");
    assert!(shortfall.windows(2).all(|w| w[0].1 <= w[1].1 + 1e-9), "fewer steps never widen it: {shortfall:?}");
}

/// The shifted cosine schedule (`noise_shift`): shift 1 is MDM's schedule bit for bit, and
/// shift s gives ᾱ'(x) = ᾱ(x) / (ᾱ(x) + s²(1 − ᾱ(x))) with ᾱ(x) = cos²((x + 0.008)/1.008 · π/2),
/// the cumulative product starting from ᾱ'(0) as MDM's `betas_for_alpha_bar` does
/// (cumprod_i = ᾱ'((i + 1)/T) / ᾱ'(0); no β clipped at 0.999 at these steps), so that the
/// SNR ᾱ/(1 − ᾱ) of a noisy step is divided by about s².
#[test]
fn the_shifted_schedule_divides_every_steps_snr_by_the_shift_squared() {
    use train::learn::diffusion::Schedule;
    assert_eq!(Schedule::shifted_cosine(1000, 1.0), Schedule::cosine(1000));
    let (base, shifted) = (Schedule::cosine(1000), Schedule::shifted_cosine(1000, 4.0));
    let closed = |x: f64| ((x + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    let moved = |x: f64| closed(x) / (closed(x) + 16.0 * (1.0 - closed(x)));
    let snr = |a: f64| a / (1.0 - a);
    for i in [0, 10, 100, 500, 900, 980] {
        let expected = moved((i + 1) as f64 / 1000.0) / moved(0.0);
        assert!((shifted.alphas_cumprod[i] - expected).abs() < 1e-9, "step {i}");
        if i >= 100 {
            let ratio = snr(base.alphas_cumprod[i]) / snr(shifted.alphas_cumprod[i]);
            assert!((ratio - 16.0).abs() < 0.16, "step {i}: SNR ratio {ratio}");
        }
    }
    assert!(shifted.betas.iter().all(|&b| b > 0.0 && b <= 0.999));
}
