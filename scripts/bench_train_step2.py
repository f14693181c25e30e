"""One stage-2 training step in PyTorch with the same model, MANO passes and losses as
`train::run::train_step::<Stage2>` (BENCH_STAGE=2 cargo bench -p train --bench step), for the
flex-vs-PyTorch ratio that scripts/bench_train.sh prints.

The hand model is synthetic with MANO's sizes (778 vertices, 1538 faces, 16 joints in MANO's
tree, 10 betas, 135 pose correctives; the licensed MANO is not shipped): the cost depends
only on the sizes. The step: the condition (psi, C, E_map gathered from a 778 x 16
embedding, the residual w (h(z_t) - o_j*) from MANO of z_t without grad), the denoiser
(as scripts/bench_train_step.py), MANO of z_hat with grad and of z without, the six losses
(data, joints, velocity, attraction, consistency, penetration with a chunked brute-force
nearest-vertex search and vertex normals without grad), backward, the gradient norm, Adam.
Usage: python scripts/bench_train_step2.py --threads N [--steps 1] [--batch 32]
"""

import argparse
import time

import torch
from torch import nn

from bench_train_step import CONDITION, POINTS, Denoiser, cosine_schedule

V, F, J, BETAS, HAND = 778, 1538, 16, 10, 99
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
LEVELS = [[1, 4, 7, 10, 13], [2, 5, 8, 11, 14], [3, 6, 9, 12, 15]]
TIPS = [744, 320, 443, 554, 671]


class Mano:
    def __init__(self, g):
        self.template = torch.rand(V, 3, generator=g) * 0.1
        self.shapedirs = torch.randn(BETAS, V * 3, generator=g) * 1e-3
        self.posedirs = torch.randn(135, V * 3, generator=g) * 1e-3
        self.regressor = torch.softmax(torch.randn(J, V, generator=g) * 4, 1)
        self.weights = torch.softmax(torch.randn(V, J, generator=g) * 4, 1)
        self.faces = torch.randint(0, V, (F, 3), generator=g)
        incidence = torch.zeros(V, F)
        for k in range(3):
            incidence[self.faces[:, k], torch.arange(F)] = 1.0
        self.incidence = incidence

    def shape(self, betas):
        v = self.template + (betas @ self.shapedirs).reshape(-1, V, 3)
        return v, torch.einsum("jv,nvc->njc", self.regressor, v)

    def forward(self, hands, shaped, joints_rest):
        n = hands.shape[0]
        x = hands[:, 3:].reshape(n, J, 6)
        normalise = lambda a: a / torch.sqrt((a * a).sum(-1, keepdim=True) + 1e-12)
        b1 = normalise(x[..., :3])
        b2 = normalise(x[..., 3:] - (b1 * x[..., 3:]).sum(-1, keepdim=True) * b1)
        rot = torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], -1)
        feature = (rot[:, 1:] - torch.eye(3)).reshape(n, 135)
        posed = shaped + (feature @ self.posedirs).reshape(n, V, 3)
        world_rot = [None] * J
        world_pos = [None] * J
        world_rot[0], world_pos[0] = rot[:, 0], joints_rest[:, 0]
        for level in LEVELS:
            parents = [PARENTS[j] for j in level]
            pr = torch.stack([world_rot[p] for p in parents], 1)
            pp = torch.stack([world_pos[p] for p in parents], 1)
            offset = joints_rest[:, level] - joints_rest[:, parents]
            r = pr @ rot[:, level]
            t = (pr @ offset[..., None])[..., 0] + pp
            for k, j in enumerate(level):
                world_rot[j], world_pos[j] = r[:, k], t[:, k]
        g_r, g_t = torch.stack(world_rot, 1), torch.stack(world_pos, 1)
        shift = g_t - (g_r @ joints_rest[..., None])[..., 0]
        a = torch.cat([g_r, shift[..., None]], -1).reshape(n, J, 12)
        blended = torch.einsum("vj,njk->nvk", self.weights, a).reshape(n, V, 3, 4)
        vertices = (blended[..., :3] @ posed[..., None])[..., 0] + blended[..., 3] + hands[:, None, :3]
        joints = torch.cat([g_t + hands[:, None, :3], vertices[:, TIPS]], 1)
        return vertices, joints

    def normals(self, vertices):
        a, b, c = (vertices[:, self.faces[:, k]] for k in range(3))
        faces = torch.cross(b - a, c - a, dim=-1)
        summed = torch.einsum("vf,nfc->nvc", self.incidence, faces)
        return summed / torch.sqrt((summed * summed).sum(-1, keepdim=True) + 1e-12)


def penetration(mano, vertices, objects, chunk=64):
    n = vertices.shape[0]
    with torch.no_grad():
        fixed = vertices.detach()
        nearest = torch.cat([torch.cdist(objects[s : s + chunk], fixed[s : s + chunk]).argmin(2) for s in range(0, n, chunk)])
        normals = mano.normals(fixed)
        h = torch.gather(fixed, 1, nearest[..., None].expand(-1, -1, 3))
        nn_ = torch.gather(normals, 1, nearest[..., None].expand(-1, -1, 3))
        inside = ((h - objects) * nn_).sum(-1) > 0
    h = torch.gather(vertices, 1, nearest[..., None].expand(-1, -1, 3))
    distance = torch.sqrt(((objects - h) ** 2).sum(-1) + 1e-12)
    return (distance * inside).sum(), inside.sum()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, required=True)
    parser.add_argument("--steps", type=int, default=1)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--window", type=int, default=120)
    parser.add_argument("--dim", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    b, frames, dim = args.batch, args.window, args.dim
    n = b * frames
    manos = [Mano(g), Mano(g)]
    condition = CONDITION + POINTS + POINTS * dim + 2 * V * 3
    model = Denoiser(2 * HAND, condition, 512, 4, 4, 1024, 0.1, 1002)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, eps=1e-8)
    sqrt_a, sqrt_1ma = cosine_schedule(1000)
    embedding = torch.randn(V, dim)
    times, mano_times, pen_times = [], [], []
    for step in range(args.steps + 1):
        valid = torch.ones(b, frames, dtype=torch.bool)
        z = torch.randn(b, frames, 2 * HAND) * 0.1
        psi = torch.randn(b, frames, CONDITION)
        contact = torch.rand(b, frames, POINTS)
        nearest = torch.randint(0, V, (b, frames, POINTS))
        objects = torch.randn(2, n, 512, 3) * 0.05
        corr = torch.randint(0, 512, (2, n, V))
        weights = torch.rand(2, n, V)
        betas = torch.randn(2, n, BETAS)
        t = torch.randint(0, 999, (b,))
        started = time.perf_counter()
        mano_seconds = 0.0
        shapes = [manos[s].shape(betas[s]) for s in range(2)]
        e_map = embedding[nearest].reshape(b, frames, POINTS * dim)
        noise = torch.randn_like(z)
        z_t = sqrt_a[t][:, None, None] * z + sqrt_1ma[t][:, None, None] * noise
        residual = []
        with torch.no_grad():
            m0 = time.perf_counter()
            for s in range(2):
                h, _ = manos[s].forward(z_t[..., s * HAND : (s + 1) * HAND].reshape(n, HAND), *shapes[s])
                target = torch.gather(objects[s], 1, corr[s][..., None].expand(-1, -1, 3))
                residual.append(((h - target) * weights[s][..., None]).reshape(b, frames, V * 3))
            mano_seconds += time.perf_counter() - m0
        cond = torch.cat([psi, contact, e_map] + residual, 2)
        z_hat = model(z_t, t, cond, valid)
        terms = torch.zeros(6)
        total = 0.0
        pen_seconds = 0.0
        for s in range(2):
            m0 = time.perf_counter()
            v_hat, j_hat = manos[s].forward(z_hat[..., s * HAND : (s + 1) * HAND].reshape(n, HAND), *shapes[s])
            with torch.no_grad():
                v_true, j_true = manos[s].forward(z[..., s * HAND : (s + 1) * HAND].reshape(n, HAND), *shapes[s])
            mano_seconds += time.perf_counter() - m0
            data = ((z_hat[..., s * HAND : (s + 1) * HAND] - z[..., s * HAND : (s + 1) * HAND]) ** 2).mean()
            joints = ((j_hat - j_true) ** 2).mean()
            step_hat = j_hat.reshape(b, frames, -1).diff(dim=1)
            step_true = j_true.reshape(b, frames, -1).diff(dim=1)
            velocity = ((step_hat - step_true) ** 2).mean()
            distance = torch.sqrt(((v_hat - v_true) ** 2).sum(-1) + 1e-12)
            attraction = (distance * weights[s]).sum() / weights[s].sum()
            c = contact[..., s * 512 : (s + 1) * 512].reshape(n, 512)
            at = torch.gather(v_hat, 1, nearest[..., s * 512 : (s + 1) * 512].reshape(n, 512, 1).expand(-1, -1, 3))
            d = torch.sqrt(((at - objects[s]) ** 2).sum(-1) + 1e-12)
            p2d = torch.sqrt(-2 * 0.01**2 * torch.log(c.clamp(min=1e-6)))
            consistency = ((d - p2d).abs() * c).sum() / c.sum()
            p0 = time.perf_counter()
            pen_sum, pen_count = penetration(manos[s], v_hat, objects[s])
            pen_seconds += time.perf_counter() - p0
            pen = pen_sum / pen_count.clamp(min=1)
            total = total + data + joints + velocity + attraction + consistency + pen
        value = total.item()
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        norm = torch.sqrt(sum((p.grad**2).sum() for p in model.parameters() if p.grad is not None)).item()
        optimizer.step()
        seconds = time.perf_counter() - started
        warm = " (warm-up)" if step == 0 else ""
        print(
            f"  step {step}: {seconds:.3f} s (MANO passes {mano_seconds:.3f} s, penetration {pen_seconds:.3f} s), "
            f"loss {value:.4f}, grad norm {norm:.3f}{warm}",
            flush=True,
        )
        if step > 0:
            times.append(seconds)
            mano_times.append(mano_seconds)
            pen_times.append(pen_seconds)
    mean = sum(times) / len(times)
    print(
        f"pytorch {torch.__version__} stage2 step threads={args.threads}: mean {mean:.3f} s over {len(times)} steps; "
        f"MANO passes {sum(mano_times) / len(times):.3f} s, penetration {sum(pen_times) / len(times):.3f} s"
    )


if __name__ == "__main__":
    main()
