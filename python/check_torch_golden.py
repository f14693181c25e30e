"""Checks python/manidext_torch.py against burn: for the tiny runs under python/golden/,
`manidext_torch.load(run)` on the fixed input of train/tests/it/torch_golden.rs must give
burn's output (golden.safetensors) within 1e-5 (|torch - burn| / max(|burn|, 1)), and
its sinusoid table must be burn's.

Usage: python python/check_torch_golden.py   (needs torch; prints the worst difference per
stage and exits 1 when one is over). CI needs no PyTorch: the Rust test checks that the
golden is still burn's output.
"""

import os
import sys

import torch

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, here)
import manidext_torch  # noqa: E402

TOLERANCE = 1e-5


def check(stage):
    run = os.path.join(here, "golden", f"stage{stage}")
    golden, meta = manidext_torch.read_safetensors(os.path.join(run, "golden.safetensors"))
    model = manidext_torch.load(run)
    frames, stride = int(meta["frames"]), int(meta["stride"])
    width, condition = int(meta["input"]), int(meta["condition"])
    valid_frames = [int(v) for v in meta["valid"].split(",")]
    t = torch.tensor([int(v) for v in meta["t"].split(",")], dtype=torch.int64)
    b = len(valid_frames)
    i = torch.arange(b * frames * width, dtype=torch.float64)
    x_t = torch.sin(0.37 * i + 0.1).float().reshape(b, frames, width)
    i = torch.arange(b * frames * condition, dtype=torch.float64)
    c = (0.5 * torch.cos(0.11 * i + 0.3)).float().reshape(b, frames, condition)
    valid = torch.arange(frames)[None] < torch.tensor(valid_frames)[:, None]
    table = golden["sinusoids"]
    table_diff = (model.pe - table).abs().max().item()
    with torch.no_grad():
        out = model(x_t, t, c, valid).reshape(-1)[::stride]
    want = golden["output"]
    diff = ((out - want).abs() / want.abs().clamp(min=1.0)).max().item()
    ok = diff <= TOLERANCE and table_diff <= 1e-6
    print(
        f"stage {stage}: step {model.step}, {out.numel()} outputs, worst |torch - burn| / max(|burn|, 1) = {diff:.2e}, "
        f"sinusoid table {table_diff:.1e}: {'ok' if ok else 'FAILED'}"
    )
    return ok


if __name__ == "__main__":
    torch.set_num_threads(1)
    results = [check(stage) for stage in (1, 2)]
    sys.exit(0 if all(results) else 1)
