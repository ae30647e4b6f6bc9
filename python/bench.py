"""Throughput of the Python package beside the Rust figure, same machine, same run.

For each round: ``benchmark perf bev`` (the Rust ``Env`` stepping with 64 px observations, one
thread: its ``env_steps_per_sec_64``), then ``DrivingEnv`` (one environment, one thread) driven
by its route follower as ``perf bev`` is and driven by random actions, and
``DrivingVectorEnv`` with 16 environments (the machine's cores), all in downtown with 50
vehicles and 30 walkers and 64 px observations. The random actions are drawn before the clock
starts, so only the environment is timed. Rounds alternate the measurements so that a change
in the machine's load shows in all of them; the report gives every round and the median.

Usage: python bench.py [--benchmark target/release/benchmark] [--steps 5000] [--rounds 3]
       [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import time

import sys

import numpy as np

# This folder holds the package's Python sources without the native module: import the
# installed wheel instead (python bench.py puts this folder first on the path).
sys.path = [x for x in sys.path if pathlib.Path(x or ".").resolve() != pathlib.Path(__file__).resolve().parent]

import urbandrive  # noqa: E402

SCENE = dict(town="downtown", vehicles=50, walkers=30, weather="ClearNoon", bev_size=64)


def rust_rate(binary: str, steps: int) -> float:
    out = subprocess.run(
        [binary, "perf", "bev", "--json", "--quiet", "--frames", "200", "--steps", str(steps)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return float(json.loads(out)["env_steps_per_sec_64"])


def single_rate(steps: int, seed: int) -> float:
    env = urbandrive.DrivingEnv(**SCENE)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 2)).astype(np.float32)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def follower_rate(steps: int, seed: int) -> float:
    """``DrivingEnv`` driven by its route follower, the driver of ``perf bev``: the same
    simulation as the Rust figure (random actions keep the ego wiggling near its start, another
    scene with other contacts), so the ratio is the cost of the Python layer alone."""
    env = urbandrive.DrivingEnv(**SCENE)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.follower_action())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vector_rate(n: int, steps: int, seed: int, copy: bool) -> float:
    env = urbandrive.DrivingVectorEnv(num_envs=n, copy=copy, **SCENE)
    rounds = max(1, steps // n)
    actions = np.random.default_rng(seed).uniform(-1, 1, (rounds, n, 2)).astype(np.float32)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return rounds * n / (time.perf_counter() - t0)


def main() -> None:
    repo = pathlib.Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--benchmark", default=str(repo / "target" / "release" / "benchmark"))
    p.add_argument("--steps", type=int, default=5000, help="steps timed per measurement")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args()
    rows = {
        "rust_perf_bev": [],
        "python_1_env_follower": [],
        "python_1_env": [],
        "python_16_envs": [],
        "python_16_envs_copy": [],
    }
    for r in range(a.rounds):
        rows["rust_perf_bev"].append(rust_rate(a.benchmark, a.steps))
        rows["python_1_env_follower"].append(follower_rate(a.steps, 100 + r))
        rows["python_1_env"].append(single_rate(a.steps, 100 + r))
        rows["python_16_envs"].append(vector_rate(16, 4 * a.steps, 100 + r, copy=False))
        rows["python_16_envs_copy"].append(vector_rate(16, 4 * a.steps, 100 + r, copy=True))
    med = {k: statistics.median(v) for k, v in rows.items()}
    rust = med["rust_perf_bev"]
    result = {
        "load_average": os.getloadavg(),
        "cores": os.cpu_count(),
        "steps_per_sec": rows,
        "median": med,
        "share_of_rust": {k: v / rust for k, v in med.items()},
    }
    if a.json:
        print(json.dumps(result))
        return
    print(f"env steps/s with 64 px observations, {a.rounds} rounds (load {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores)")
    for k, v in rows.items():
        print(f"  {k:22s} median {med[k]:8.0f}  ({med[k] / rust:6.1%} of Rust)  rounds {', '.join(f'{x:.0f}' for x in v)}")


if __name__ == "__main__":
    main()
