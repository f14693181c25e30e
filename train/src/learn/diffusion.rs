//! DDPM as MDM runs it (`diffusion/gaussian_diffusion.py`, `respace.py`; TRAINING.md,
//! Diffusion): the cosine schedule in f64, `q_sample`, the network predicting x0, the
//! fixed-small posterior, respacing to K steps and the ancestral sampling loop. Shared by
//! both stages and by sampling.
//!
//! - `ᾱ(s) = cos²((s + 0.008)/1.008 · π/2)`, `β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), 0.999)`,
//!   `ᾱ_i = Π_{k≤i}(1 − β_k)`, `ᾱ_prev = [1, ᾱ_0 … ᾱ_{T−2}]`.
//! - `x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε`.
//! - `μ = β_t√ᾱ_prev/(1−ᾱ_t) · x̂0 + (1−ᾱ_prev)√α_t/(1−ᾱ_t) · x_t`,
//!   `σ²_t = β_t(1−ᾱ_prev)/(1−ᾱ_t)`, log σ² clipped (σ²_0 replaced by σ²_1),
//!   `x_{t−1} = μ + 1[t≠0] σ_t ε`.
//! - Respacing keeps steps S and rebuilds `β'_k = 1 − ᾱ_{S_k}/ᾱ_{S_{k−1}}`; the network
//!   is called with the original step `S_k`.
//! - DDIM (Song et al. 2021, eq. 12; MDM's `ddim_sample`) over the same (respaced) schedule:
//!   `ε̂ = (x_t − √ᾱ_t x̂0)/√(1−ᾱ_t)`, `σ_t = η √((1−ᾱ_prev)/(1−ᾱ_t)) √(1−ᾱ_t/ᾱ_prev)`,
//!   `x_{t−1} = √ᾱ_prev x̂0 + √(1−ᾱ_prev−σ_t²) ε̂ + 1[t≠0] σ_t ε`; η = 0 is deterministic,
//!   η = 1 has DDPM's posterior variance β̃_t (not its clipped log at t = 0, where σ is 0).

use burn::tensor::{Tensor, TensorData};

/// Steps of the base schedule (MDM, the paper).
pub const DIFFUSION_STEPS: usize = 1000;

/// How each denoising step draws x_{t−1} from the prediction x̂0 and x_t.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Update {
    /// The ancestral step from the posterior `q(x_{t−1} | x_t, x̂0)` (MDM's `p_sample`).
    #[default]
    Ddpm,
    /// DDIM's step with noise scale η (0: deterministic).
    Ddim { eta: f64 },
}

impl Update {
    /// Whether a step other than the last draws noise.
    pub fn draws_noise(&self) -> bool {
        match self {
            Update::Ddpm => true,
            Update::Ddim { eta } => *eta != 0.0,
        }
    }
}

impl std::fmt::Display for Update {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Update::Ddpm => write!(f, "ddpm"),
            Update::Ddim { eta } => write!(f, "ddim (eta {eta})"),
        }
    }
}

/// A noise schedule with every coefficient the training and sampling steps use (f64).
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub sqrt_alphas_cumprod: Vec<f64>,
    pub sqrt_one_minus_alphas_cumprod: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    pub posterior_log_variance_clipped: Vec<f64>,
    pub posterior_mean_coef1: Vec<f64>,
    pub posterior_mean_coef2: Vec<f64>,
    /// Step k of this schedule is step `timesteps[k]` of the base one (the network's input).
    pub timesteps: Vec<usize>,
}

/// `ᾱ(s)` of the cosine schedule.
fn alpha_bar(s: f64) -> f64 {
    ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2)
}

impl Schedule {
    /// MDM's cosine schedule of `steps` steps (`betas_for_alpha_bar`, β ≤ 0.999).
    pub fn cosine(steps: usize) -> Schedule {
        assert!(steps >= 2, "a schedule needs at least two steps");
        let t = steps as f64;
        let betas =
            (0..steps).map(|i| (1.0 - alpha_bar((i + 1) as f64 / t) / alpha_bar(i as f64 / t)).min(0.999)).collect();
        Schedule::from_betas(betas, (0..steps).collect())
    }

    /// The cosine schedule with its signal-to-noise ratio divided by `shift²` at every step
    /// (`ᾱ' = ᾱ / (ᾱ + shift² (1 − ᾱ))`, β ≤ 0.999; Hoogeboom et al. 2023's shifted schedule
    /// for high-dimensional targets): `shift = 1` is [`Schedule::cosine`] bit for bit.
    pub fn shifted_cosine(steps: usize, shift: f64) -> Schedule {
        if shift == 1.0 {
            return Schedule::cosine(steps);
        }
        assert!(steps >= 2, "a schedule needs at least two steps");
        let t = steps as f64;
        let shifted = |x: f64| {
            let a = alpha_bar(x);
            a / (a + shift * shift * (1.0 - a))
        };
        let betas =
            (0..steps).map(|i| (1.0 - shifted((i + 1) as f64 / t) / shifted(i as f64 / t)).min(0.999)).collect();
        Schedule::from_betas(betas, (0..steps).collect())
    }

    fn from_betas(betas: Vec<f64>, timesteps: Vec<usize>) -> Schedule {
        let n = betas.len();
        let mut alphas_cumprod = Vec::with_capacity(n);
        let mut product = 1.0;
        for b in &betas {
            product *= 1.0 - b;
            alphas_cumprod.push(product);
        }
        let alphas_cumprod_prev: Vec<f64> =
            std::iter::once(1.0).chain(alphas_cumprod[..n - 1].iter().copied()).collect();
        let each = |f: &dyn Fn(usize) -> f64| -> Vec<f64> { (0..n).map(f).collect() };
        let posterior_variance = each(&|i| betas[i] * (1.0 - alphas_cumprod_prev[i]) / (1.0 - alphas_cumprod[i]));
        // σ²_0 is 0: its log is replaced by σ²_1's (MDM, improved DDPM)
        let posterior_log_variance_clipped =
            each(&|i| if i == 0 { posterior_variance[1].ln() } else { posterior_variance[i].ln() });
        Schedule {
            sqrt_alphas_cumprod: each(&|i| alphas_cumprod[i].sqrt()),
            sqrt_one_minus_alphas_cumprod: each(&|i| (1.0 - alphas_cumprod[i]).sqrt()),
            posterior_mean_coef1: each(&|i| betas[i] * alphas_cumprod_prev[i].sqrt() / (1.0 - alphas_cumprod[i])),
            posterior_mean_coef2: each(&|i| {
                (1.0 - alphas_cumprod_prev[i]) * (1.0 - betas[i]).sqrt() / (1.0 - alphas_cumprod[i])
            }),
            posterior_variance,
            posterior_log_variance_clipped,
            alphas_cumprod,
            alphas_cumprod_prev,
            betas,
            timesteps,
        }
    }

    /// The base steps the network sees for steps `t` of this schedule.
    pub fn timesteps_of(&self, t: &[usize]) -> Vec<usize> {
        t.iter().map(|&k| self.timesteps[k]).collect()
    }

    pub fn len(&self) -> usize {
        self.betas.len()
    }

    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// MDM's `space_timesteps(T, [K])`: K steps evenly spread over the base steps, the
    /// stride `(T−1)/(K−1)` rounded half to even as Python's `round`.
    pub fn spaced_steps(base: usize, keep: usize) -> Result<Vec<usize>, String> {
        if keep == 0 || keep > base {
            return Err(format!("cannot respace {base} diffusion steps to {keep}: expected 1 to {base}"));
        }
        let stride = if keep == 1 { 1.0 } else { (base - 1) as f64 / (keep - 1) as f64 };
        let mut steps: Vec<usize> = (0..keep).map(|i| (i as f64 * stride).round_ties_even() as usize).collect();
        steps.dedup();
        Ok(steps)
    }

    /// This schedule respaced to `keep` steps (`respace.py`): the kept steps' ᾱ are the
    /// base ones, their β rebuilt from consecutive ᾱ.
    pub fn respaced(&self, keep: usize) -> Result<Schedule, String> {
        let steps = Schedule::spaced_steps(self.len(), keep)?;
        if steps.len() < 2 {
            return Err(format!("respacing to {keep} step(s) leaves no posterior to sample"));
        }
        let mut last = 1.0;
        let betas = steps
            .iter()
            .map(|&s| {
                let beta = 1.0 - self.alphas_cumprod[s] / last;
                last = self.alphas_cumprod[s];
                beta
            })
            .collect();
        let timesteps = steps.iter().map(|&s| self.timesteps[s]).collect();
        Ok(Schedule::from_betas(betas, timesteps))
    }

    /// Per-sample coefficient `values[t_b]` as a tensor broadcastable against `like`
    /// (`[B, 1, …, 1]`).
    fn per_sample<const D: usize>(values: &[f64], t: &[usize], like: &Tensor<D>) -> Tensor<D> {
        let dims = like.dims();
        assert_eq!(dims[0], t.len(), "one step per sample");
        let mut shape = [1usize; D];
        shape[0] = t.len();
        let data: Vec<f32> = t.iter().map(|&k| values[k] as f32).collect();
        Tensor::from_data(TensorData::new(data, shape), &like.device())
    }

    /// `x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε`, step `t[b]` for sample b.
    pub fn q_sample<const D: usize>(&self, x0: Tensor<D>, t: &[usize], noise: Tensor<D>) -> Tensor<D> {
        let a = Self::per_sample(&self.sqrt_alphas_cumprod, t, &x0);
        let s = Self::per_sample(&self.sqrt_one_minus_alphas_cumprod, t, &x0);
        x0 * a + noise * s
    }

    /// The posterior mean `μ(x̂0, x_t)` and its standard deviation `σ_t` (fixed small,
    /// from the clipped log-variance), per sample.
    pub fn posterior<const D: usize>(&self, x0_hat: Tensor<D>, x_t: Tensor<D>, t: &[usize]) -> (Tensor<D>, Tensor<D>) {
        let c1 = Self::per_sample(&self.posterior_mean_coef1, t, &x_t);
        let c2 = Self::per_sample(&self.posterior_mean_coef2, t, &x_t);
        let std: Vec<f64> = self.posterior_log_variance_clipped.iter().map(|l| (0.5 * l).exp()).collect();
        let sigma = Self::per_sample(&std, t, &x_t);
        (x0_hat * c1 + x_t * c2, sigma)
    }

    /// One ancestral step from `x_t` at step `k` of this schedule: `μ + 1[k≠0] σ_k ε`.
    pub fn p_sample<const D: usize>(&self, x0_hat: Tensor<D>, x_t: Tensor<D>, k: usize, noise: Tensor<D>) -> Tensor<D> {
        let batch = x_t.dims()[0];
        let (mean, sigma) = self.posterior(x0_hat, x_t, &vec![k; batch]);
        if k == 0 { mean } else { mean + noise * sigma }
    }

    /// DDIM's step at step `k` of this schedule as `a x̂0 + b x_t + σ ε` (f64): with
    /// `c = √(1−ᾱ_prev−σ²)`, `b = c/√(1−ᾱ_k)` and `a = √ᾱ_prev − b √ᾱ_k` (the ε̂ of x̂0 folded
    /// in, so no division by the small √(1−ᾱ) of the last steps reaches the values).
    pub fn ddim_coefficients(&self, k: usize, eta: f64) -> (f64, f64, f64) {
        let (ac, prev) = (self.alphas_cumprod[k], self.alphas_cumprod_prev[k]);
        let sigma = eta * ((1.0 - prev) / (1.0 - ac)).sqrt() * (1.0 - ac / prev).sqrt();
        let c = (1.0 - prev - sigma * sigma).max(0.0).sqrt();
        let b = c / (1.0 - ac).sqrt();
        (prev.sqrt() - b * ac.sqrt(), b, sigma)
    }

    /// One step from `x_t` at step `k` of this schedule with `update`; `noise` is called
    /// only when the step draws noise (not at k = 0, not for DDIM with η = 0).
    pub fn step<const D: usize>(
        &self,
        update: Update,
        x0_hat: Tensor<D>,
        x_t: Tensor<D>,
        k: usize,
        noise: impl FnOnce() -> Tensor<D>,
    ) -> Tensor<D> {
        match update {
            Update::Ddpm => {
                let eps = if k == 0 { x_t.zeros_like() } else { noise() };
                self.p_sample(x0_hat, x_t, k, eps)
            }
            Update::Ddim { eta } => {
                let (a, b, sigma) = self.ddim_coefficients(k, eta);
                let mean = x0_hat * (a as f32) + x_t * (b as f32);
                if k == 0 || sigma == 0.0 { mean } else { mean + noise() * (sigma as f32) }
            }
        }
    }

    /// The ancestral sampling loop from `x_T`: for k = K−1 … 0 the denoiser predicts x̂0
    /// from `(x_k, base step timesteps[k])`, and x_{k−1} is drawn from the posterior with
    /// `noise(k)`. Returns x_0.
    pub fn sample<const D: usize>(
        &self,
        x_start: Tensor<D>,
        denoise: impl FnMut(Tensor<D>, usize) -> Tensor<D>,
        noise: impl FnMut(usize) -> Tensor<D>,
    ) -> Tensor<D> {
        self.sample_with(Update::Ddpm, x_start, denoise, noise)
    }

    /// [`Schedule::sample`] with any [`Update`].
    pub fn sample_with<const D: usize>(
        &self,
        update: Update,
        x_start: Tensor<D>,
        mut denoise: impl FnMut(Tensor<D>, usize) -> Tensor<D>,
        mut noise: impl FnMut(usize) -> Tensor<D>,
    ) -> Tensor<D> {
        let mut x = x_start;
        for k in (0..self.len()).rev() {
            let x0_hat = denoise(x.clone(), self.timesteps[k]);
            x = self.step(update, x0_hat, x, k, || noise(k));
        }
        x
    }
}
