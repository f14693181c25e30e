#!/usr/bin/env python3
"""Reference values of MDM's diffusion (diffusion/gaussian_diffusion.py, respace.py), written
here in numpy float64 from MDM's formulas, for train/tests/it/diffusion.rs:

    python3 -m venv /tmp/refvenv && /tmp/refvenv/bin/pip install numpy
    /tmp/refvenv/bin/python scripts/diffusion_reference.py   # → train/tests/fixtures/diffusion_reference.json

- cosine schedule: alpha_bar(s) = cos((s + 0.008) / 1.008 * pi / 2) ** 2,
  beta_i = min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), 0.999)   (betas_for_alpha_bar)
- alphas_cumprod, alphas_cumprod_prev = [1, ac[:-1]], sqrt(ac), sqrt(1 - ac)
- posterior_variance = beta (1 - ac_prev) / (1 - ac); log-variance clipped: log([pv[1], pv[1:]])
- posterior_mean_coef1 = beta sqrt(ac_prev) / (1 - ac); coef2 = (1 - ac_prev) sqrt(alpha) / (1 - ac)
- space_timesteps(T, [K]): frac_stride = (T - 1) / (K - 1), steps round(i * frac_stride) (Python's
  round: ties to even); respaced betas 1 - ac[s_k] / ac[s_{k-1}] (ac before the first: 1)
- DDIM (MDM's ddim_sample, guided-diffusion's): eps = (sqrt(1/ac) x_t - x0) / sqrt(1/ac - 1),
  sigma = eta sqrt((1 - ac_prev) / (1 - ac)) sqrt(1 - ac / ac_prev),
  x_prev = x0 sqrt(ac_prev) + sqrt(1 - ac_prev - sigma^2) eps + [t != 0] sigma noise; the chain
  over the schedule respaced to 10 steps with the denoiser x0(x_t, t) = 0.5 x_t + 0.001 t
"""

import json
import math
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "train", "tests", "fixtures", "diffusion_reference.json")


def cosine_betas(T, max_beta=0.999):
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.array([min(1 - f((i + 1) / T) / f(i / T), max_beta) for i in range(T)], dtype=np.float64)


def coefficients(betas):
    alphas = 1.0 - betas
    ac = np.cumprod(alphas, axis=0)
    ac_prev = np.append(1.0, ac[:-1])
    pv = betas * (1.0 - ac_prev) / (1.0 - ac)
    return {
        "betas": betas,
        "alphas_cumprod": ac,
        "alphas_cumprod_prev": ac_prev,
        "sqrt_alphas_cumprod": np.sqrt(ac),
        "sqrt_one_minus_alphas_cumprod": np.sqrt(1.0 - ac),
        "posterior_variance": pv,
        "posterior_log_variance_clipped": np.log(np.append(pv[1], pv[1:])),
        "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
        "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
    }


def space_timesteps(T, K):
    frac_stride = 1 if K <= 1 else (T - 1) / (K - 1)
    cur, taken = 0.0, []
    for _ in range(K):
        taken.append(round(cur))
        cur += frac_stride
    return sorted(set(taken))


def respace(base_ac, keep):
    last, betas = 1.0, []
    for i, a in enumerate(base_ac):
        if i in keep:
            betas.append(1 - a / last)
            last = a
    return np.array(betas)


def ddim_chains(base_ac, T, K=10):
    keep = space_timesteps(T, K)
    c = coefficients(respace(base_ac, set(keep)))
    ac, ac_prev = c["alphas_cumprod"], c["alphas_cumprod_prev"]
    rng = np.random.default_rng(7)
    x_T = rng.normal(size=(4, 3))
    noises = rng.normal(size=(K, 4, 3))  # noises[k]: the noise of step k
    chains = {}
    for eta in (0.0, 0.5, 1.0):
        x, xs = x_T, []
        for k in reversed(range(K)):
            x0 = 0.5 * x + 0.001 * keep[k]
            eps = (np.sqrt(1.0 / ac[k]) * x - x0) / np.sqrt(1.0 / ac[k] - 1.0)
            sigma = eta * np.sqrt((1 - ac_prev[k]) / (1 - ac[k])) * np.sqrt(1 - ac[k] / ac_prev[k])
            mean = x0 * np.sqrt(ac_prev[k]) + np.sqrt(1 - ac_prev[k] - sigma ** 2) * eps
            x = mean + (sigma * noises[k] if k != 0 else 0.0)
            xs.append(x.tolist())
        chains[str(eta)] = xs
    return {"steps": K, "timesteps": keep, "x_T": x_T.tolist(), "noise": noises.tolist(), "chains": chains}


def main():
    T = 1000
    base = coefficients(cosine_betas(T))
    out = {"T": T, "full": {k: v.tolist() for k, v in base.items()}, "respaced": {}}
    for K in (50, 100, 1000):
        keep = space_timesteps(T, K)
        c = coefficients(respace(base["alphas_cumprod"], set(keep)))
        if K == T:  # no respacing: the steps and betas are the base ones
            c = {"betas": c["betas"]}
        out["respaced"][str(K)] = {"timesteps": keep, **{k: v.tolist() for k, v in c.items()}}
    # q_sample of fixed x0 and noise at a few t
    rng = np.random.default_rng(3)
    x0 = rng.normal(size=(4, 3))
    noise = rng.normal(size=(4, 3))
    ts = [0, 10, 500, 999]
    xt = np.stack([base["sqrt_alphas_cumprod"][t] * x0[i] + base["sqrt_one_minus_alphas_cumprod"][t] * noise[i]
                   for i, t in enumerate(ts)])
    out["q_sample"] = {"x0": x0.tolist(), "noise": noise.tolist(), "t": ts, "x_t": xt.tolist()}
    out["ddim"] = ddim_chains(base["alphas_cumprod"], T)
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as fh:
        json.dump(out, fh)
    print("wrote", OUT)


if __name__ == "__main__":
    main()
