"""The default preset's encoder pre-training step in PyTorch, beside ``benchmark perf train``.

A replica of the network and loss that ``agent_core::features`` pre-trains for the ``default``
preset, timed the way ``perf train`` times the real step, so that the Rust figure has a
reference measured on the same machine in the same minutes (the host's speed moves by a third
from one day to the next, so a figure from another session says little):

- the encoder of ``agent_core::encoder`` with the preset's widths 32-64-128-256 on 15×64×64
  u8 rasters (patch 4, three 2×2 stride-2 merges, a final 2×2 grid, flatten → 256), the
  measurement MLP 2 → 64 → 64 on the speed entries, fusion 320 → 256, ReLU after every layer;
- the three throw-away heads (hidden 256): action (tanh, steer weighted 20× accel as the
  preset's ``action_weights``), reward on [f, a], hazards (sigmoid, 4 kinds), all MSE, summed
  with weights 1;
- batch 64, Adam at 3e-4, ``torch.set_num_threads(threads)``.

Three layouts of the image branch, all the same function class as ours:

- ``conv``: ``Conv2d`` with kernel = stride (4, then 2, 2, 2), channels-first, as one writes it
  in PyTorch;
- ``conv_tuned``: the same with the channels-last memory format and Adam's fused CPU kernel
  (``fused=True``), the fastest PyTorch variant found on the 2-core AMD EPYC;
- ``tokens``: the raster cut into 4×4 patches once per step (a ``reshape``/``permute`` of the
  u8 batch, in the hierarchical Z-order of ``agent_core::PatchLayout``) and every layer a
  ``Linear`` on rows, our matmul formulation.

Each step converts the u8 batch to float (/255) and runs forward, backward and Adam; the
rasters are drawn once, with the sparsity of a real BEV (about 4 % of the values nonzero).
The replica does *not* render the rasters or read the hazard targets back from them: the Rust
step's ``sample_ms`` and ``targets_ms`` have no counterpart here, so compare PyTorch's step
with Rust's whole step (``step_ms``, render and targets included), which favours PyTorch.

With ``--benchmark PATH`` the script alternates ``PATH perf train --json`` (its
``pretrain.step_ms``) with the three replicas for ``--rounds`` rounds (ABAB), so that both
sides see the same load.

Usage: python pretrain_step_torch.py [--steps 300] [--warmup 20] [--threads 2] [--rounds 2]
       [--benchmark target/release/benchmark] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time

import torch
from torch import nn

CHANNELS, SIZE, PATCH = 15, 64, 4
WIDTHS = [32, 64, 128, 256]
IMAGE_FEATURE, MEAS_IN, MEAS_HIDDEN, FEATURE = 256, 2, 64, 256
HEAD_HIDDEN, HAZARDS, BATCH, LR = 256, 4, 64, 3e-4
ACTION_WEIGHTS = (20.0, 1.0)
DENSITY = 0.04
LAYOUTS = ("conv", "conv_tuned", "tokens")


def mlp(inp: int, out: int) -> nn.Sequential:
    """A throw-away head: inp → 256 → out, ReLU between."""
    return nn.Sequential(nn.Linear(inp, HEAD_HIDDEN), nn.ReLU(), nn.Linear(HEAD_HIDDEN, out))


class ConvImage(nn.Module):
    """The image branch as strided convolutions (kernel = stride)."""

    def __init__(self) -> None:
        super().__init__()
        layers, c = [], CHANNELS
        for i, w in enumerate(WIDTHS):
            k = PATCH if i == 0 else 2
            layers += [nn.Conv2d(c, w, k, stride=k), nn.ReLU()]
            c = w
        self.convs = nn.Sequential(*layers)
        grid = SIZE // (PATCH * 2 ** (len(WIDTHS) - 1))
        self.flatten = nn.Linear(grid * grid * WIDTHS[-1], IMAGE_FEATURE)

    def forward(self, bev_u8: torch.Tensor) -> torch.Tensor:
        x = bev_u8.float() / 255.0
        return torch.relu(self.flatten(self.convs(x).flatten(1)))


class TokenImage(nn.Module):
    """The image branch as row matmuls on 4×4 patches in Z-order (our formulation)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Linear(CHANNELS * PATCH * PATCH, WIDTHS[0])
        self.merges = nn.ModuleList(
            nn.Linear(4 * WIDTHS[i - 1], WIDTHS[i]) for i in range(1, len(WIDTHS))
        )
        grid = SIZE // (PATCH * 2 ** (len(WIDTHS) - 1))
        self.grid = grid
        self.flatten = nn.Linear(grid * grid * WIDTHS[-1], IMAGE_FEATURE)

    def tokens(self, bev_u8: torch.Tensor) -> torch.Tensor:
        """(B, C, S, S) u8 → (B·tokens, C·P²) float, tokens in hierarchical Z-order."""
        b, levels, g = bev_u8.shape[0], len(WIDTHS) - 1, self.grid
        x = bev_u8.float() / 255.0
        # (B, C, g, 2, 2, 2, P, g, 2, 2, 2, P): y = (gy, l2, l1, l0, py), x likewise.
        x = x.reshape(b, CHANNELS, g, *([2] * levels), PATCH, g, *([2] * levels), PATCH)
        # Order: batch, gy, gx, then (ly_k, lx_k) from the coarsest level down, then the
        # patch's C, py, px (the values of one token).
        yl = [3 + i for i in range(levels)]
        xl = [4 + levels + 1 + i for i in range(levels)]
        order = [0, 2, 3 + levels + 1]
        for ly, lx in zip(yl, xl):
            order += [ly, lx]
        order += [1, 3 + levels, len(x.shape) - 1]
        return x.permute(*order).reshape(-1, CHANNELS * PATCH * PATCH)

    def forward(self, bev_u8: torch.Tensor) -> torch.Tensor:
        b = bev_u8.shape[0]
        h = torch.relu(self.stem(self.tokens(bev_u8)))
        for m in self.merges:
            h = torch.relu(m(h.reshape(h.shape[0] // 4, 4 * h.shape[1])))
        return torch.relu(self.flatten(h.reshape(b, -1)))


class Pretrainer(nn.Module):
    """Encoder, measurement MLP, fusion and the three heads of the pre-training objective."""

    def __init__(self, layout: str) -> None:
        super().__init__()
        self.image = ConvImage() if layout == "conv" else TokenImage()
        self.meas = nn.Sequential(
            nn.Linear(MEAS_IN, MEAS_HIDDEN), nn.ReLU(), nn.Linear(MEAS_HIDDEN, MEAS_HIDDEN)
        )
        self.fusion = nn.Linear(IMAGE_FEATURE + MEAS_HIDDEN, FEATURE)
        self.action = mlp(FEATURE, 2)
        self.reward = mlp(FEATURE + 2, 1)
        self.hazard = mlp(FEATURE, HAZARDS)
        self.register_buffer("weights", torch.tensor(ACTION_WEIGHTS))

    def loss(self, bev, meas, action, reward, hazard) -> torch.Tensor:
        img = self.image(bev)
        f = torch.relu(self.fusion(torch.cat([img, torch.relu(self.meas(meas))], 1)))
        pred = torch.tanh(self.action(f))
        bc = (((pred - action) ** 2) * self.weights).mean()
        rw = ((self.reward(torch.cat([f, action], 1)).squeeze(1) - reward) ** 2).mean()
        hz = ((torch.sigmoid(self.hazard(f)) - hazard) ** 2).mean()
        return bc + rw + hz


def batch(gen: torch.Generator):
    """A batch with a BEV's sparsity and targets in their ranges."""
    shape = (BATCH, CHANNELS, SIZE, SIZE)
    mask = torch.rand(shape, generator=gen) < DENSITY
    values = torch.randint(1, 256, shape, generator=gen, dtype=torch.int32)
    bev = (mask * values).to(torch.uint8)
    meas = torch.randn(BATCH, MEAS_IN, generator=gen)
    action = torch.rand(BATCH, 2, generator=gen) * 2 - 1
    reward = torch.randn(BATCH, generator=gen)
    hazard = torch.rand(BATCH, HAZARDS, generator=gen)
    return bev, meas, action, reward, hazard


def time_replica(layout: str, steps: int, warmup: int) -> dict:
    """Mean milliseconds of a full step (convert, forward, backward, Adam) over `steps`."""
    torch.manual_seed(1)
    gen = torch.Generator().manual_seed(1)
    tuned = layout == "conv_tuned"
    model = Pretrainer("tokens" if layout == "tokens" else "conv")
    data = [batch(gen) for _ in range(8)]
    if tuned:
        model = model.to(memory_format=torch.channels_last)
        data = [(d[0].contiguous(memory_format=torch.channels_last), *d[1:]) for d in data]
    opt = torch.optim.Adam(model.parameters(), lr=LR, fused=tuned or None)
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        model.loss(*data[i % len(data)]).backward()
        opt.step()
    ms = (time.perf_counter() - t0) * 1e3 / steps
    params = sum(p.numel() for p in model.parameters())
    return {"layout": layout, "step_ms": ms, "parameters": params}


def time_rust(binary: str, steps: int) -> dict:
    """`perf train --json`'s pre-training step (its other measurements cut to a minimum)."""
    out = subprocess.run(
        [binary, "perf", "train", "--json", "--quiet", "--pretrain-steps", str(steps),
         "--updates", "10", "--steps", "10"],
        check=True, capture_output=True, text=True,
    ).stdout
    p = json.loads(out)["pretrain"]
    return {"step_ms": p["step_ms"], "profile": p}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--benchmark", help="the benchmark binary, to alternate with perf train")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rounds = []
    for r in range(args.rounds):
        row = {"round": r}
        if args.benchmark:
            row["rust"] = time_rust(args.benchmark, args.steps)
        for layout in LAYOUTS:
            row[layout] = time_replica(layout, args.steps, args.warmup)
        rounds.append(row)
        if not args.json:
            line = f"round {r}: " + ", ".join(
                f"torch {layout} {row[layout]['step_ms']:.1f} ms" for layout in LAYOUTS
            )
            if "rust" in row:
                line += f"; rust step {row['rust']['step_ms']:.1f} ms"
            print(line, flush=True)
    result = {"torch": torch.__version__, "threads": args.threads, "steps": args.steps,
              "rounds": rounds}
    if args.json:
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
