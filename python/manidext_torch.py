"""A manidext training run's denoiser in PyTorch.

    import manidext_torch
    model = manidext_torch.load("runs/stage1")            # newest checkpoint, eval mode
    x0_hat = model(x_t, t, condition, valid)              # [B, L, input]

`load(run_dir, step=None)` reads the run's `run.json` (model sizes, window, diffusion
steps), picks the newest complete checkpoint under `checkpoints/` (or `step-{step:07}`),
checks its `model.safetensors` against the sha256 in that checkpoint's `state.json`, and
loads it into `Denoiser`, the same network as burn's (`train/src/learn/model.rs`): input
Linear; condition MLP (Linear, SiLU, Linear) added to the frame tokens; the timestep token
pe[t] -> Linear -> SiLU -> Linear prepended; sinusoidal positions; dropout; a post-norm
transformer encoder (GELU) with a key padding mask; output Linear on the frames.

The inputs are in the network's units, as in training: with `normalise = true` (the
default) x_t and the condition are standardised by the run's `norm_stats.json`, and the
output x0_hat is standardised too. `valid` is a bool [B, L] (False = padded frame); `t` an
int64 [B] of base diffusion steps (0 .. diffusion_steps - 1).

What differs from burn's files, and how it is mapped: burn stores a Linear's weight as
[in, out] (y = x W + b), PyTorch as [out, in]; burn's attention has four Linears
(query, key, value, output), PyTorch's `in_proj` stacks the first three; burn's LayerNorm
has gamma/beta, PyTorch weight/bias. burn's norm_1 follows the attention and norm_2 the
feed-forward (post-norm), as PyTorch's norm1/norm2.

Needs only torch (the safetensors file is parsed here). The check against burn's own
output: `python python/check_torch_golden.py` (see python/golden/README.md).
"""

import hashlib
import json
import math
import os
import struct

import torch
from torch import nn

__all__ = ["Denoiser", "load", "read_safetensors", "sinusoids", "torch_state"]


def sinusoids(length, channels, max_timescale=10000):
    """burn's `generate_sinusoids`: row i = [sin(i w_0), cos(i w_0), sin(i w_1), ...] with
    w_j = exp(2j * -ln(max_timescale) / channels), rounded to f32 where burn rounds (its
    arithmetic is f32): the transcendental functions in f64 and rounded once, the products
    in f32, so that the table matches burn's to an ulp even at i = 999."""
    f32 = torch.float32
    increment = (-torch.tensor(math.log(max_timescale), dtype=f32)) / torch.tensor(channels, dtype=f32)
    k = torch.arange(0, channels, 2, dtype=f32)
    div = torch.exp((k * increment).double()).to(f32)
    angle = torch.arange(length, dtype=f32)[:, None] * div[None]
    table = torch.stack([torch.sin(angle.double()), torch.cos(angle.double())], -1).to(f32)
    return table.reshape(length, channels)


class Denoiser(nn.Module):
    """The denoiser both stages share; its parameters are named as PyTorch names them."""

    def __init__(self, width, condition, latent, layers, heads, ff, dropout, positions):
        super().__init__()
        self.input = nn.Linear(width, latent)
        self.condition_in = nn.Linear(condition, latent)
        self.condition_out = nn.Linear(latent, latent)
        self.time_in = nn.Linear(latent, latent)
        self.time_out = nn.Linear(latent, latent)
        layer = nn.TransformerEncoderLayer(
            latent, heads, ff, dropout, activation="gelu", batch_first=True, norm_first=False, layer_norm_eps=1e-5
        )
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.output = nn.Linear(latent, width)
        self.dropout = nn.Dropout(dropout)
        # a constant, as in burn: not saved with the weights
        self.register_buffer("pe", sinusoids(positions, latent), persistent=False)

    def forward(self, x_t, t, condition, valid):
        b, frames, _ = x_t.shape
        if frames + 1 > self.pe.shape[0]:
            raise ValueError(f"window {frames} must lie below {self.pe.shape[0] - 1} (the run's positions)")
        token = self.time_out(nn.functional.silu(self.time_in(self.pe[t])))
        tokens = self.input(x_t) + self.condition_out(nn.functional.silu(self.condition_in(condition)))
        sequence = torch.cat([token[:, None], tokens], 1) + self.pe[: frames + 1][None]
        sequence = self.dropout(sequence)
        # key padding mask, True = padded; the timestep token is never masked
        mask = torch.cat([torch.zeros(b, 1, dtype=torch.bool, device=valid.device), ~valid], 1)
        encoded = self.encoder(sequence, src_key_padding_mask=mask)
        return self.output(encoded[:, 1:])


_DTYPES = {"F32": torch.float32, "F64": torch.float64, "F16": torch.float16, "BF16": torch.bfloat16}


def read_safetensors(path):
    """(tensors, metadata) of a safetensors file: name -> tensor, and the `__metadata__` map."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 8:
        raise ValueError(f"{path}: not a safetensors file (shorter than its header length)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8 or n > 100 << 20:
        raise ValueError(f"{path}: not a safetensors file (header length {n})")
    header = json.loads(data[8 : 8 + n])
    metadata = header.pop("__metadata__", {}) or {}
    body = memoryview(data)[8 + n :]
    tensors = {}
    for name, entry in header.items():
        dtype = _DTYPES.get(entry["dtype"])
        if dtype is None:
            raise ValueError(f"{path}: {name} has dtype {entry['dtype']}, which this reader does not take")
        start, end = entry["data_offsets"]
        shape = entry["shape"]
        count = math.prod(shape)
        if not 0 <= start <= end <= len(body) or end - start != count * torch.empty((), dtype=dtype).element_size():
            raise ValueError(f"{path}: {name}'s offsets do not match its shape {shape}")
        flat = torch.frombuffer(bytearray(body[start:end]), dtype=dtype) if count else torch.empty(0, dtype=dtype)
        tensors[name] = flat.reshape(shape)
    return tensors, metadata


def torch_state(burn):
    """PyTorch's state dict of `Denoiser` from burn's tensors (names and layouts mapped)."""
    state = {}
    used = set()

    def take(name):
        if name not in burn:
            raise KeyError(f"model.safetensors has no {name}")
        used.add(name)
        return burn[name]

    def linear(ours, theirs):
        state[f"{ours}.weight"] = take(f"{theirs}.weight").t().contiguous()
        state[f"{ours}.bias"] = take(f"{theirs}.bias")

    for name in ["input", "condition_in", "condition_out", "time_in", "time_out", "output"]:
        linear(name, name)
    layers = sorted({int(k.split(".")[2]) for k in burn if k.startswith("encoder.layers.")})
    if layers != list(range(len(layers))):
        raise KeyError(f"model.safetensors has encoder layers {layers}")
    for i in layers:
        b, p = f"encoder.layers.{i}", f"encoder.layers.{i}"
        qkv = [take(f"{b}.mha.{n}.weight").t() for n in ("query", "key", "value")]
        state[f"{p}.self_attn.in_proj_weight"] = torch.cat(qkv, 0).contiguous()
        state[f"{p}.self_attn.in_proj_bias"] = torch.cat([take(f"{b}.mha.{n}.bias") for n in ("query", "key", "value")])
        linear(f"{p}.self_attn.out_proj", f"{b}.mha.output")
        linear(f"{p}.linear1", f"{b}.pwff.linear_inner")
        linear(f"{p}.linear2", f"{b}.pwff.linear_outer")
        for k in (1, 2):
            state[f"{p}.norm{k}.weight"] = take(f"{b}.norm_{k}.gamma")
            state[f"{p}.norm{k}.bias"] = take(f"{b}.norm_{k}.beta")
    left = sorted(set(burn) - used)
    if left:
        raise KeyError(f"model.safetensors has tensors this model does not use: {left[:5]}")
    return state, len(layers)


def _checkpoint(run_dir, step):
    root = os.path.join(run_dir, "checkpoints")
    found = []
    for name in os.listdir(root) if os.path.isdir(root) else []:
        if not name.startswith("step-") or name.endswith(".tmp"):
            continue
        try:
            with open(os.path.join(root, name, "state.json")) as f:
                state = json.load(f)
        except (OSError, ValueError):
            continue  # incomplete: state.json is written last
        found.append((state["step"], os.path.join(root, name), state))
    found.sort(key=lambda s: s[0])
    if step is not None:
        found = [f for f in found if f[0] == step]
    if not found:
        raise FileNotFoundError(f"{run_dir}: no complete checkpoint" + ("" if step is None else f" at step {step}"))
    return found[-1]


def load(run_dir, step=None, device="cpu"):
    """The denoiser of the run at `run_dir` (newest complete checkpoint, or `step`), in eval
    mode on `device`. Its `run` attribute holds run.json and `step` the checkpoint's step."""
    with open(os.path.join(run_dir, "run.json")) as f:
        run = json.load(f)
    config = run["config"]
    model_config = config["model"]
    at, path, state = _checkpoint(run_dir, step)
    weights = os.path.join(path, "model.safetensors")
    with open(weights, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    expected = dict(state.get("files", [])).get("model.safetensors")
    if expected is not None and expected != digest:
        raise ValueError(f"{weights}: sha256 {digest} differs from state.json's {expected}")
    burn, _ = read_safetensors(weights)
    tensors, layers = torch_state(burn)
    if layers != model_config["layers"]:
        raise ValueError(f"{weights} has {layers} encoder layers, run.json says {model_config['layers']}")
    width, latent = burn["input.weight"].shape
    condition = burn["condition_in.weight"].shape[0]
    if latent != model_config["latent"]:
        raise ValueError(f"{weights} has latent {latent}, run.json says {model_config['latent']}")
    positions = max(config["diffusion_steps"], config["window"] + 1) + 1
    model = Denoiser(
        width,
        condition,
        latent,
        layers,
        model_config["heads"],
        model_config["feed_forward"],
        model_config["dropout"],
        positions,
    )
    model.load_state_dict(tensors, strict=True)
    model.run = run
    model.step = at
    return model.to(device).eval()
