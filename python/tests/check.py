"""The Python package's checks, run by CI against the installed wheel.

1. Gymnasium's own ``check_env`` on ``DrivingEnv`` (any warning it raises fails the check).
2. A 1,000-step random-action run (episodes reset as they end): every observation inside the
   observation space, the infos as documented, every ended episode scored.
3. Determinism: two environments, same seed and actions, identical observations, rewards and
   world digests; and the same episode driven by a bare Rust ``sim::Env``
   (``_core.reference_rollout``) gives the same bytes.
4. The vector environment: its sub-environment ``i`` reset with ``seed + i`` and autoreset
   repeats ``DrivingEnv``'s episodes bit for bit (for 1 and 2 threads); Gymnasium's
   ``make`` / ``make_vec`` with the registered id.
5. The route follower, from Python and natively in Rust (``bench.py``'s reference): the same
   episode either way.
6. Bad arguments fail with the exception and the message a user needs.

Usage: python check.py   (exit 1 on the first failure, with what failed)
"""

import hashlib
import os
import pathlib
import sys
import tempfile
import time
import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import urbandrive
from urbandrive import _core

REPO = pathlib.Path(__file__).resolve().parents[2]
SUMO_NET = REPO.parent / "shared" / "maps" / "carla" / "Town01.net.xml"


def fail(msg: str) -> None:
    print(f"python package check FAILED: {msg}", file=sys.stderr)
    sys.exit(1)


def check_gymnasium() -> None:
    # Through gymnasium.make, so that the environment has a spec and check_env also tries the
    # other render modes; the checker runs on the unwrapped environment, as it asks.
    env = gym.make("urbandrive/Driving-v0", render_mode="rgb_array", route=0).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    if caught:
        fail("check_env warned: " + "; ".join(str(w.message) for w in caught))
    frame = env.render()
    if frame.shape != (64, 64, 3) or frame.dtype != np.uint8:
        fail(f"render() gave {frame.shape} {frame.dtype}, expected (64, 64, 3) uint8")
    big = urbandrive.DrivingEnv(render_mode="rgb_array", render_scale=3)
    big.reset(seed=0)
    if big.render().shape != (192, 192, 3):
        fail("render_scale=3 did not give a 192 px picture")
    print("check_env: passed (no warnings); render: RGB arrays")


def check_random_run(steps: int = 1000) -> None:
    env = urbandrive.DrivingEnv()
    env.action_space.seed(7)
    obs, info = env.reset(seed=7)
    ended, infractions = [], 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        if obs not in env.observation_space:
            fail("an observation of the random run is outside the observation space")
        if not isinstance(reward, float) or not np.isfinite(reward):
            fail(f"reward {reward!r} is not a finite float")
        infractions += len(info["infractions"])
        if terminated or truncated:
            score = info.get("score")
            if score is None or not {"driving_score", "route_completion", "infraction_score", "success"} <= set(score):
                fail(f"an ended episode's info has no full score: {info}")
            if not 0.0 <= score["driving_score"] <= 100.0:
                fail(f"driving score {score['driving_score']} outside [0, 100]")
            if truncated != (score["termination"] in ("timeout", "step_limit")):
                fail(f"termination {score['termination']} but truncated={truncated}")
            ended.append(score)
            obs, info = env.reset()
    rate = steps / (time.perf_counter() - t0)
    ends = ", ".join(f"{s['termination']} (DS {s['driving_score']:.1f})" for s in ended) or "none"
    print(f"random run: {steps} steps at {rate:.0f} steps/s, {infractions} infractions, episodes ended: {ends}")


def rollout(env, seed: int, actions) -> tuple:
    obs, _ = env.reset(seed=seed)
    bevs, meas, rewards, digests = [obs["bev"]], [obs["measurements"]], [], [env.state_digest()]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        bevs.append(obs["bev"])
        meas.append(obs["measurements"])
        rewards.append(r)
        digests.append(env.state_digest())
        if term or trunc:
            break
    return np.stack(bevs), np.stack(meas), np.array(rewards), digests


def check_determinism(steps: int = 300) -> None:
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
    actions[:, 1] = np.abs(actions[:, 1])  # mostly forward, so the episode meets traffic
    kw = dict(town="downtown", route=3, vehicles=50, walkers=30, weather="WetNoon")
    a = rollout(urbandrive.DrivingEnv(**kw), 11, actions)
    b = rollout(urbandrive.DrivingEnv(**kw), 11, actions)
    for name, x, y in zip(("BEVs", "measurements", "rewards"), a, b):
        if x.shape != y.shape or not np.array_equal(x, y):
            fail(f"two runs with the same seed differ in their {name}")
    if a[3] != b[3]:
        fail("two runs with the same seed differ in their state digests")
    bev, meas, rewards, digests = _core.reference_rollout(
        "downtown", 3, 11, 50, 30, "WetNoon", 64, [tuple(map(float, x)) for x in actions]
    )
    bev = np.frombuffer(bev, np.uint8).reshape(-1, 15, 64, 64)
    if bev.shape != a[0].shape or not np.array_equal(bev, a[0]):
        fail("DrivingEnv's BEVs differ from a bare sim::Env's with the same seed and actions")
    if not np.array_equal(np.array(meas, np.float32), a[1]) or not np.array_equal(np.array(rewards), a[2]):
        fail("DrivingEnv's measurements or rewards differ from a bare sim::Env's")
    if digests != a[3]:
        fail("DrivingEnv's state digests differ from a bare sim::Env's")
    other = rollout(urbandrive.DrivingEnv(**kw), 12, actions)
    if other[0].shape == a[0].shape and np.array_equal(other[0], a[0]):
        fail("seeds 11 and 12 gave the same episode")
    h = hashlib.sha256(a[0].tobytes()).hexdigest()[:16]
    print(
        f"determinism: {len(a[0])} observations identical in two runs and equal to sim::Env's "
        f"(BEV sha256 {h}, final state digest {a[3][-1]:016x})"
    )


def digest(bev: np.ndarray) -> str:
    return hashlib.sha1(bev.tobytes()).hexdigest()


def check_vector(n: int = 3, steps: int = 150) -> None:
    kw = dict(town="hamlet", max_steps=40, vehicles=10, walkers=10)
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (steps, n, 2)).astype(np.float32)
    # The sub-environments as single environments: reset with seed 20 + i, reset again when an
    # episode ends, the action of a reset step unused (next-step autoreset).
    expected = []
    for i in range(n):
        env = urbandrive.DrivingEnv(**kw)
        obs, _ = env.reset(seed=20 + i)
        trace, ended = [digest(obs["bev"])], False
        for t in range(steps):
            if ended:
                obs, _ = env.reset()
                ended = False
            else:
                obs, _, term, trunc, _ = env.step(actions[t, i])
                ended = term or trunc
            trace.append(digest(obs["bev"]))
        expected.append(trace)
    for threads in (1, 2):
        venv = urbandrive.DrivingVectorEnv(num_envs=n, num_threads=threads, **kw)
        obs, _ = venv.reset(seed=20)
        traces = [[digest(obs["bev"][i])] for i in range(n)]
        scored = 0
        for t in range(steps):
            obs, rewards, term, trunc, infos = venv.step(actions[t])
            if obs not in venv.observation_space:
                fail("a vector observation is outside the observation space")
            if rewards.shape != (n,) or term.shape != (n,) or infos["infractions"].shape != (n, 8):
                fail("vector step outputs have the wrong shapes")
            if "_score" in infos:
                scored += int(infos["_score"].sum())
                for i in np.flatnonzero(infos["_score"]):
                    if venv.episode_score(int(i)) is None:
                        fail(f"sub-environment {i} ended without a score")
            for i in range(n):
                traces[i].append(digest(obs["bev"][i]))
        if traces != expected:
            bad = [i for i in range(n) if traces[i] != expected[i]]
            fail(f"vector env ({threads} threads): sub-environments {bad} differ from DrivingEnv's episodes")
        if scored == 0:
            fail("no vector episode ended although max_steps=40")
    venv = urbandrive.DrivingVectorEnv(num_envs=2, copy=False, render_mode="rgb_array", **kw)
    obs, _ = venv.reset(seed=1)
    obs2, *_ = venv.step(np.zeros((2, 2), np.float32))
    if obs2["bev"] is not obs["bev"]:
        fail("copy=False did not return the shared buffer")
    if len(venv.render()) != 2:
        fail("vector render() did not give one frame per sub-environment")
    made = gym.make("urbandrive/Driving-v0", town="hamlet")
    made.reset(seed=0)
    made.step(made.action_space.sample())
    vec = gym.make_vec("urbandrive/Driving-v0", num_envs=2, town="hamlet")
    vec.reset(seed=0)
    vec.step(vec.action_space.sample())
    print(
        f"vector env: {n} sub-environments over {steps} steps with autoresets equal DrivingEnv's "
        f"episodes bit for bit with 1 and 2 threads; gymnasium.make and make_vec work"
    )


def check_follower(steps: int = 150) -> None:
    """The route follower drives along the route (no traffic: it is blind to it), the same in
    a single and a vector environment."""
    kw = dict(town="hamlet", vehicles=0, walkers=0)
    env = urbandrive.DrivingEnv(**kw)
    _, info = env.reset(seed=3)
    length, actions = info["route_length_m"], []
    for _ in range(steps):
        a = env.follower_action()
        if a.shape != (2,) or a.dtype != np.float32 or not np.all(np.abs(a) <= 1.0):
            fail(f"follower_action() gave {a!r}, expected float32 [steer, accel] in [-1, 1]")
        actions.append(a)
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    driven = length * info["route_completion"] / 100.0
    if driven < 40.0:
        fail(f"the route follower drove {driven:.1f} m of its route in {len(actions)} steps (expected >= 40)")
    venv = urbandrive.DrivingVectorEnv(num_envs=2, **kw)
    venv.reset(seed=3)
    for a in actions[:20]:
        both = venv.follower_actions()
        if both.shape != (2, 2) or not np.array_equal(both[0], a):
            fail("the vector environment's follower actions differ from DrivingEnv's")
        venv.step(both)
    print(f"route follower: {driven:.0f} m along its route in {len(actions)} steps, the same in a vector environment")


def check_native_follow(max_steps: int = 120) -> None:
    """The Rust reference of ``bench.py`` (``Core.follow``: the follower driving in Rust)
    simulates what stepping ``DrivingEnv`` with ``follower_action()`` does: the same steps, the
    same final world and the same score; and it refuses an ended episode."""
    kw = dict(town="downtown", route=5, max_steps=max_steps)
    env, native = urbandrive.DrivingEnv(**kw), urbandrive.DrivingEnv(**kw)
    env.reset(seed=11)
    native.reset(seed=11)
    steps, ended = 0, False
    while not ended:
        _, _, term, trunc, info = env.step(env.follower_action())
        steps, ended = steps + 1, term or trunc
    done = 0
    while done < steps:
        n, seconds = native._core.follow(0, 7)
        if n == 0 or seconds < 0.0:
            fail(f"Core.follow gave ({n}, {seconds}) in a running episode")
        done += n
    if done != steps or native.state_digest() != env.state_digest():
        fail(f"Core.follow drove {done} steps to another state than DrivingEnv's {steps} steps")
    if native._core.score(0) != info["score"]:
        fail("Core.follow's episode scored differently from DrivingEnv's")
    try:
        native._core.follow(0, 1)
    except RuntimeError as e:
        if "ended" not in str(e):
            fail(f"Core.follow on an ended episode: {e}")
    else:
        fail("Core.follow stepped an ended episode")
    print(f"native follower: the same {steps} steps, final state and score as DrivingEnv's")


def expect_error(kind, words, **kw) -> None:
    try:
        urbandrive.DrivingEnv(**kw)
    except kind as e:
        msg = str(e)
        if not all(w in msg for w in words):
            fail(f"{kw}: the error {msg!r} does not name {words}")
        return
    except Exception as e:  # noqa: BLE001 - the wrong exception is the failure reported
        fail(f"{kw}: raised {type(e).__name__} ({e}), expected {kind.__name__}")
    fail(f"{kw}: accepted, expected {kind.__name__}")


def check_errors() -> None:
    expect_error(ValueError, ["atlantis", "downtown"], town="atlantis")
    expect_error(FileNotFoundError, ["nowhere.net.xml"], town="/nowhere.net.xml")
    expect_error(ValueError, ["vehicle", "town"], vehicle=3)
    expect_error(TypeError, ["vehicle"], vehicle=3)
    expect_error(ValueError, ["weather", "Sunny"], weather="Sunny")
    expect_error(ValueError, ["route=99", "23"], route=99)
    expect_error(ValueError, ["bev_size"], bev_size=8)
    expect_error(ValueError, ["walkers=-1"], walkers=-1)
    expect_error(ValueError, ["route_length"], route_length=(500, 100))
    expect_error(ValueError, ["terminal_reward"], terminal_reward="huge")
    with tempfile.TemporaryDirectory() as tmp:
        bad = pathlib.Path(tmp) / "not-a-net.net.xml"
        bad.write_text("<net><edge id='a'>")
        expect_error(ValueError, ["not-a-net.net.xml", "XML"], town=str(bad))
    env = urbandrive.DrivingEnv(town="hamlet")
    try:
        env.step([0.0, 0.0])
        fail("step() before reset() was accepted")
    except RuntimeError:
        pass
    print("bad arguments: ValueError / FileNotFoundError naming the problem")


def check_sumo() -> None:
    if not SUMO_NET.is_file():
        if os.environ.get("REQUIRE_ALL_TESTS") == "1":
            fail(f"{SUMO_NET} is missing (REQUIRE_ALL_TESTS=1)")
        print(f"SUMO network: {SUMO_NET} not found, not checked")
        return
    env = urbandrive.DrivingEnv(town=str(SUMO_NET))
    env.reset(seed=4)
    for _ in range(20):
        env.step([0.0, 0.5])
    print(f"SUMO network: {SUMO_NET.name} loads and drives (route {env._core.route_length(0):.0f} m)")


if __name__ == "__main__":
    t0 = time.perf_counter()
    check_gymnasium()
    check_random_run()
    check_determinism()
    check_vector()
    check_follower()
    check_native_follow()
    check_errors()
    check_sumo()
    print(f"python package: all checks passed in {time.perf_counter() - t0:.1f} s")
