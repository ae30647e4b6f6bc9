"""Checks that the Python crate resolves `sim`'s dependency tree as the main workspace does.

The wheel's crate (python/Cargo.toml) is its own workspace. Cargo reuses the release artifacts
of `cargo test --release --workspace` for the crates below `sim` only if each of them gets the
same version, features and profile in both builds (`sim` itself, a path crate, is hashed by its
path relative to the workspace root and always compiles again); one extra or missing feature
on a crate near the bottom (serde, rand, bytemuck) recompiles the whole tree, minutes on CI's
two cores. This script compares cargo's two unit graphs (what each build would compile, with
features and profile; nothing is built) and names every shared unit that differs, with the features to add to the last block of
python/Cargo.toml's [dependencies] (or the version to align in python/Cargo.lock).

Usage: python3 python/tests/features.py   (from the repository root; exit 1 on a difference)
"""

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
#: Packages of the Python crate's own (the bindings and PyO3), not shared with the main build.
OWN = ("urbandrive", "pyo3", "pyo3-ffi", "pyo3-build-config", "once_cell", "target-lexicon")


def units(cmd: list, cwd: pathlib.Path) -> list:
    """Cargo's unit graph of `cmd` (stable cargo prints it with RUSTC_BOOTSTRAP=1; nothing is
    built)."""
    env = dict(os.environ, RUSTC_BOOTSTRAP="1")
    out = subprocess.run(
        cmd + ["--unit-graph", "-Z", "unstable-options"],
        cwd=cwd,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out)["units"]


def name(unit: dict) -> str:
    """`name@version` of a unit's package."""
    return unit["pkg_id"].rsplit("#", 1)[-1].split("/")[-1]


def signature(unit: dict) -> tuple:
    """What decides a unit's build hash, besides its dependencies' (compared separately, as
    units of their own)."""
    return (
        name(unit),
        unit["target"]["name"],
        unit["mode"],
        unit["platform"],
        tuple(sorted(unit["features"])),
        json.dumps(unit["profile"], sort_keys=True),
    )


def main() -> int:
    try:
        main_units = units(["cargo", "test", "--release", "--workspace", "--no-run"], ROOT)
        py_units = units(["cargo", "rustc", "--release", "--lib", "--locked"], ROOT / "python")
    except subprocess.CalledProcessError as e:
        print(f"cargo failed:\n{e.stderr}", file=sys.stderr)
        return 1
    main_sigs = {signature(u) for u in main_units}
    main_names = {name(u) for u in main_units}
    shared = [u for u in py_units if name(u) in main_names and name(u).split("@")[0] not in OWN]
    problems = []
    for u in shared:
        if signature(u) not in main_sigs:
            others = [s for s in main_sigs if s[:4] == signature(u)[:4]]
            there = [list(s[4]) for s in others] or "no such unit"
            problems.append(
                f"{name(u)} ({u['target']['name']}, {u['mode']}): features here {sorted(u['features'])}, "
                f"in the main build {there}"
            )
    if problems:
        print(
            "python/Cargo.toml resolves crates of sim's tree differently from "
            "`cargo test --release --workspace`, so the wheel build would recompile them (align the "
            "last block of python/Cargo.toml's [dependencies], or python/Cargo.lock):\n  "
            + "\n  ".join(sorted(set(problems))),
            file=sys.stderr,
        )
        return 1
    print(f"python/: its {len(shared)} build units shared with the main workspace match `cargo test --release --workspace`'s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
