"""Throughput of the Python package beside the Rust figure, same machine, same run.

Two measurements of the one-environment rate against Rust's:

- **Paired, in one process** (the precise one): ``perf bev``'s episodes (route ``k % 24``,
  scenario seed ``1 + k`` from k = 100), each driven twice by the route follower: once in Rust
  by the native core's ``follow`` (``benchmark perf bev``'s loop: the follower's action and
  ``Env::step``, no Python in between) and once through ``DrivingEnv.step`` from Python, in
  alternating blocks of 50 steps (ABBA), so that both sides simulate the same states within
  milliseconds of each other and the host's load, which moves single-thread rates by a third
  from one second to the next on a shared machine, falls on both. The figure is the ratio of
  the two sides' total times; the episodes' state digests must agree at each end (the same
  work on both sides).
- **Rounds against the ``perf bev`` binary**: each round runs ``benchmark perf bev`` (its
  ``env_steps_per_sec_64``) and ``DrivingEnv`` driven by the same follower through the same
  episodes, back to back in alternating order; then ``DrivingEnv`` with random actions (drawn
  before the clock starts) and ``DrivingVectorEnv`` with 16 environments. Two processes a
  few seconds apart: their ratios carry the host's noise.

All in downtown with 50 vehicles and 30 walkers and 64 px observations; a new environment at
each episode's end as ``perf bev`` makes one, whose set-up neither side times.

Usage: python bench.py [--benchmark target/release/benchmark] [--steps 3000] [--rounds 10]
       [--episodes 24] [--json]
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


#: ``perf bev``'s scenario seed (its ``--seed`` default) and first episode index: episode k
#: drives route ``k % ROUTES`` with scenario seed ``PERF_SEED + k``.
PERF_SEED, PERF_FIRST_EPISODE = 1, 100
#: Evaluation routes of every embedded town (``benchmark towns``).
ROUTES = 24


def perf_episode(k: int) -> urbandrive.DrivingEnv:
    """A ``DrivingEnv`` reset to ``perf bev``'s episode ``k``."""
    env = urbandrive.DrivingEnv(route=k % ROUTES, **SCENE)
    env.reset(seed=PERF_SEED + k)
    return env


def follower_rate(steps: int) -> float:
    """``DrivingEnv`` driven by its route follower through ``perf bev``'s episodes (route
    ``k % 24``, scenario seed ``1 + k`` from k = 100, a new environment at each end): the
    simulation the Rust figure times, so the ratio is the cost of the Python layer alone."""
    k = PERF_FIRST_EPISODE
    # As in perf bev, only the steps are timed, not the set-up of each new episode.
    env = perf_episode(k)
    stepping = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.follower_action())
        if terminated or truncated:
            stepping += time.perf_counter() - t0
            k += 1
            env = perf_episode(k)
            t0 = time.perf_counter()
    stepping += time.perf_counter() - t0
    return steps / stepping


#: Steps per block of the paired measurement (about 15 ms of simulation).
BLOCK = 50


def paired_episode(k: int) -> tuple[float, float, int]:
    """Episode ``k`` of ``perf bev`` driven by the follower in Rust and from Python in
    alternating blocks: ``(Rust seconds, Python seconds, steps)``."""

    native, env = perf_episode(k), perf_episode(k)
    rust = python = 0.0
    steps = block = 0
    ended = False

    def python_block(n: int) -> tuple[int, float]:
        nonlocal ended
        done = 0
        t0 = time.perf_counter()
        while done < n and not ended:
            _, _, terminated, truncated, _ = env.step(env.follower_action())
            done += 1
            ended = terminated or truncated
        return done, time.perf_counter() - t0

    while not ended:
        if block % 2 == 0:
            n, r = native._core.follow(0, BLOCK)
            m, p = python_block(n)
        else:
            m, p = python_block(BLOCK)
            n, r = native._core.follow(0, m)
        if n != m:
            raise RuntimeError(f"episode {k}: Rust took {n} steps of a block, Python {m}")
        rust, python, steps, block = rust + r, python + p, steps + n, block + 1
    if native.state_digest() != env.state_digest():
        raise RuntimeError(f"episode {k}: the Rust and Python runs ended in different states")
    return rust, python, steps


def paired(episodes: int) -> dict:
    """The paired measurement over ``episodes`` of ``perf bev``'s episodes."""
    rows = [paired_episode(PERF_FIRST_EPISODE + e) for e in range(episodes)]
    rust = sum(r for r, _, _ in rows)
    python = sum(p for _, p, _ in rows)
    steps = sum(n for _, _, n in rows)
    return {
        "episodes": episodes,
        "steps": steps,
        "rust_steps_per_sec": steps / rust,
        "python_steps_per_sec": steps / python,
        "python_share": rust / python,
        "episode_shares": [r / p for r, p, _ in rows],
    }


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
    p.add_argument("--steps", type=int, default=3000, help="steps timed per measurement")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--episodes", type=int, default=24, help="episodes of the paired measurement")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args()
    rows = {
        "rust_perf_bev": [],
        "python_1_env_follower": [],
        "python_1_env": [],
        "python_16_envs": [],
        "python_16_envs_copy": [],
    }
    pair_ratio = []
    same_process = paired(a.episodes)
    for r in range(a.rounds):
        # ABBA: Rust first in even rounds, Python first in odd ones.
        if r % 2 == 0:
            rust = rust_rate(a.benchmark, a.steps)
            py = follower_rate(a.steps)
        else:
            py = follower_rate(a.steps)
            rust = rust_rate(a.benchmark, a.steps)
        rows["rust_perf_bev"].append(rust)
        rows["python_1_env_follower"].append(py)
        pair_ratio.append(py / rust)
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
        "follower_pair_ratios": pair_ratio,
        "follower_pair_ratio_median": statistics.median(pair_ratio),
        "paired_in_process": same_process,
    }
    if a.json:
        print(json.dumps(result))
        return
    sp = same_process
    print(
        f"paired in one process, {sp['episodes']} episodes ({sp['steps']} steps): Rust {sp['rust_steps_per_sec']:.0f}"
        f" steps/s, DrivingEnv {sp['python_steps_per_sec']:.0f} steps/s = {sp['python_share']:.1%} of Rust"
        f" (episodes {min(sp['episode_shares']):.0%} to {max(sp['episode_shares']):.0%})"
    )
    print(f"env steps/s with 64 px observations, {a.rounds} rounds (load {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores)")
    for k, v in rows.items():
        print(f"  {k:22s} median {med[k]:8.0f}  ({med[k] / rust:6.1%} of Rust)  rounds {', '.join(f'{x:.0f}' for x in v)}")
    print(
        f"  follower-driven DrivingEnv / perf bev, per round: median {statistics.median(pair_ratio):.1%}"
        f" (rounds {', '.join(f'{x:.0%}' for x in pair_ratio)})"
    )


if __name__ == "__main__":
    main()
