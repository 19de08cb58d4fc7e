"""The flow training step of SRIF Studio, written again in PyTorch for a timing comparison.

Same network (ConcatSquash 3 -> H -> H -> H -> 3, tanh, per-axis affines, learnable end time),
same solver (RK4, 8 steps per unit of s, through torchdiffeq), same losses (squared Chamfer both
ways with weight 10 at the target and the source, ARAP against the rest shape with per-point
best-fit rotations over 18 nearest neighbours, weight 2), Adam 1e-3, on the same point sets
(a torus of 20,000 vertices as target, shrunk by 0.9 as source, farthest point sampled to N).

    python3 -m venv bench/.venv && bench/.venv/bin/pip install torch torchdiffeq
    bench/.venv/bin/python bench/torch_flow.py --rounds 3 --out bench/torch_flow.json
    cargo run --release -- bench --flow --rounds 3 --compare bench/torch_flow.json

Writes {"N,H": milliseconds per step} for the sizes below.
"""
import argparse
import json
import os
import math
import time

import torch
from torchdiffeq import odeint


def torus(triangles):
    n = max(int(math.sqrt(triangles / 2.0)), 3)
    rings, sides = n * 2, max((n + 1) // 2, 3)
    pts = []
    for i in range(rings):
        u = i / rings * 2 * math.pi
        for j in range(sides):
            v = j / sides * 2 * math.pi
            r = 0.7 + 0.3 * math.cos(v)
            pts.append((r * math.cos(u), 0.3 * math.sin(v), r * math.sin(u)))
    return torch.tensor(pts, dtype=torch.float32)


def fps(points, k):
    n = points.shape[0]
    if k >= n:
        return points
    chosen = [0]
    dist = torch.full((n,), float("inf"))
    current = 0
    for _ in range(k - 1):
        dist = torch.minimum(dist, ((points - points[current]) ** 2).sum(1))
        current = int(torch.argmax(dist))
        chosen.append(current)
    return points[chosen]


class ConcatSquash(torch.nn.Module):
    def __init__(self, inputs, outputs):
        super().__init__()
        self.linear = torch.nn.Linear(inputs, outputs)
        self.gate = torch.nn.Linear(1, outputs)
        self.hyper = torch.nn.Linear(1, outputs, bias=False)

    def forward(self, t, x):
        tt = t.reshape(1, 1)
        return self.linear(x) * torch.sigmoid(self.gate(tt)) + self.hyper(tt)


class Flow(torch.nn.Module):
    def __init__(self, hidden, layers=4):
        super().__init__()
        dims = [3] + [hidden] * (layers - 1) + [3]
        self.layers = torch.nn.ModuleList(ConcatSquash(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.in_log_scale = torch.nn.Parameter(torch.zeros(3))
        self.in_shift = torch.nn.Parameter(torch.zeros(3))
        self.out_log_scale = torch.nn.Parameter(torch.zeros(3))
        self.out_shift = torch.nn.Parameter(torch.zeros(3))
        self.log_end_time = torch.nn.Parameter(torch.tensor(math.log(0.5)))

    def velocity(self, t, x):
        h = x
        for i, layer in enumerate(self.layers):
            h = layer(t, h)
            if i + 1 < len(self.layers):
                h = torch.tanh(h)
        return h

    def forward(self, y0, times):
        end = self.log_end_time.exp()
        x0 = (y0 - self.in_shift) * torch.exp(-self.in_log_scale)
        f = lambda s, x: self.velocity(end * s, x) * end
        xs = odeint(f, x0, times, method="rk4", options={"step_size": 1.0 / 8})
        return xs * torch.exp(self.out_log_scale) + self.out_shift


def chamfer(a, b):
    d = torch.cdist(a, b) ** 2
    return d.min(1).values.mean() + d.min(0).values.mean()


def arap(x, rest, nbr):
    e_now = x[:, None, :] - x[nbr]
    e_rest = rest[:, None, :] - rest[nbr]
    with torch.no_grad():
        cov = torch.einsum("nki,nkj->nij", e_now, e_rest)
        u, _, vt = torch.linalg.svd(cov)
        r = u @ vt
        flip = torch.det(r) < 0
        u[flip, :, 2] *= -1
        r = u @ vt
    return ((e_now - torch.einsum("nij,nkj->nki", r, e_rest)) ** 2).sum() / x.shape[0]


def step_time(n, hidden, steps=6):
    torch.manual_seed(0)
    target_all = torus(20000)
    source = fps(target_all * 0.9, n)
    target = fps(target_all, n)
    nbr = torch.cdist(source, source).topk(18, largest=False).indices
    net = Flow(hidden)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, eps=1e-8)
    times = torch.tensor([0.0, 1.0])

    def one_step():
        ys = net(source, times)
        loss = 10 * chamfer(ys[0], source) + 10 * chamfer(ys[-1], target)
        loss = loss + 2 * sum(arap(y, source, nbr) for y in ys) / len(ys)
        opt.zero_grad()
        loss.backward()
        opt.step()

    # One untimed step first, as srif bench does: it pays for the first allocations.
    one_step()
    start = time.perf_counter()
    for _ in range(steps):
        one_step()
    return (time.perf_counter() - start) * 1000.0 / steps


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="bench/torch_flow.json")
    p.add_argument("--threads", type=int, default=2)
    # The machine's timings move by 10-30 % between minutes: the fastest of a few rounds is
    # what `srif bench --flow --rounds R` reports too.
    p.add_argument("--rounds", type=int, default=1)
    # Only these rows (N,H; repeatable): `srif bench --flow --torch-python` runs one row at a
    # time, alternating with its own rounds. The other rows already in --out are kept.
    p.add_argument("--row", action="append", default=[])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = [tuple(int(v) for v in r.split(",")) for r in args.row] or [(n, h) for n in (1000, 2000, 5000) for h in (128, 256, 512)]
    result = {}
    if args.row:
        try:
            with open(args.out) as f:
                result = json.load(f)
        except (OSError, ValueError):
            result = {}
    for n, h in rows:
        ms = min(step_time(n, h) for _ in range(max(args.rounds, 1)))
        result[f"{n},{h}"] = ms
        print(f"N = {n:5}, H = {h:3}: {ms:8.1f} ms/step", flush=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(result, f, indent=1)
    os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
