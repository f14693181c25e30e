"""One stage-1 training step in PyTorch, the same model and work as `train::run::train_step`
(train/benches/step.rs), for the flex-vs-PyTorch ratio that scripts/bench_train.sh prints.

The model is python/manidext_torch.py's Denoiser, burn's network (train/src/learn/model.rs):
input Linear, condition MLP (Linear, SiLU, Linear) added to the frame tokens, the timestep
token pe[t] -> Linear -> SiLU -> Linear prepended, sinusoidal positions, dropout, a post-norm
nn.TransformerEncoder (GELU) with a key padding mask, output Linear on the frames. The step:
E_map gathered on the device from a 778 x d embedding by nearest-vertex ids, q_sample with
the cosine schedule, forward, the soft BCE + masked embedding loss, backward, the global
gradient norm, Adam (lr 1e-4, eps 1e-8).

The inputs are synthetic with the benchmark's shapes (the cost does not depend on values).
Usage: python scripts/bench_train_step.py --threads N [--steps 3] [--batch 32] [--latent 512]
"""

import argparse
import math
import os
import sys
import time

import torch
from torch import nn

# the model is python/manidext_torch.py's, the one that loads a run's weights
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from manidext_torch import Denoiser  # noqa: E402

POINTS = 2 * 512
CONDITION = 3 * 512 + 6 + 3 + 1


def cosine_schedule(steps):
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - f((i + 1) / steps) / f(i / steps), 0.999) for i in range(steps)]
    alphas = torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), 0)
    return alphas.sqrt().float(), (1 - alphas).sqrt().float()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, required=True)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--window", type=int, default=120)
    parser.add_argument("--latent", type=int, default=512)
    parser.add_argument("--dim", type=int, default=16)
    parser.add_argument("--device", default="cpu", help="cpu or cuda (scripts/gpu_check.sh)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    b, frames, dim = args.batch, args.window, args.dim
    width = POINTS * (1 + dim)
    model = Denoiser(width, CONDITION, args.latent, 4, 4, 1024, 0.1, 1002).to(device)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, eps=1e-8)
    sqrt_a, sqrt_1ma = (s.to(device) for s in cosine_schedule(1000))
    embedding = torch.randn(778, dim, device=device)
    times = []
    for step in range(args.steps + 1):
        # a batch as the loader gives it (the sample's windows are ~40 of 120 frames long)
        lengths = torch.randint(20, frames + 1, (b,), device=device)
        valid = torch.arange(frames, device=device)[None] < lengths[:, None]
        contact = torch.rand(b, frames, POINTS, device=device) * valid[..., None]
        ids = torch.randint(0, 778, (b * frames * POINTS,), device=device)
        condition = torch.randn(b, frames, CONDITION, device=device)
        t = torch.randint(0, 999, (b,), device=device)
        sync()
        started = time.perf_counter()
        point_mask = valid[..., None].float().expand(b, frames, POINTS)
        touch_mask = point_mask * (contact > 0.5)
        e_map = embedding.index_select(0, ids).reshape(b, frames, POINTS, dim) * point_mask[..., None]
        x0 = torch.cat([contact, e_map.reshape(b, frames, POINTS * dim)], 2)
        noise = torch.randn_like(x0)
        x_t = (sqrt_a[t][:, None, None] * x0 + sqrt_1ma[t][:, None, None] * noise) * valid[..., None]
        x0_hat = model(x_t, t, condition, valid)
        logits = x0_hat[..., :POINTS]
        predicted = x0_hat[..., POINTS:].reshape(b, frames, POINTS, dim)
        bce = nn.functional.softplus(logits) - contact * logits
        loss_c = (bce * point_mask).sum() / point_mask.sum().clamp(min=1)
        squared = ((predicted - e_map) ** 2).sum(3)
        loss_e = (squared * touch_mask).sum() / touch_mask.sum().clamp(min=1)
        loss = loss_c + loss_e
        value = loss.item()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.sqrt(sum((p.grad.float() ** 2).sum() for p in model.parameters() if p.grad is not None))
        norm = norm.item()
        optimizer.step()
        sync()
        seconds = time.perf_counter() - started
        warm = " (warm-up)" if step == 0 else ""
        print(f"  step {step}: {seconds:.3f} s, loss {value:.4f}, grad norm {norm:.3f}{warm}", flush=True)
        if step > 0:
            times.append(seconds)
    mean = sum(times) / len(times)
    print(
        f"pytorch {torch.__version__} step threads={args.threads} device={args.device}: mean {mean:.3f} s, "
        f"min {min(times):.3f} s over {len(times)} steps"
    )


if __name__ == "__main__":
    main()
