"""``python -m experiments.sweep``'s command line: the grid axes (``KEY=[...]``, traced hyperparameters), the
other overrides and ``memory_gb=``, or ``resume=SWEEP_DIR`` (its sweep.json's command). The work is
``host.sweep_directory``'s."""
from __future__ import annotations

import json
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.config import HYPERPARAM_KEYS
from gedisc_jax.faults import BadInput
from gedisc_jax.host.sweep_directory import MANIFEST, sweep_into_directory

from .arguments import closest, known_keys, parse_argument, resolve, resume_dir_arg, unknown_value
from .process import exit_with_help, exits_on_faults

OWN_KEYS = ("memory_gb",)


def parse_grid(argv: list[str]) -> tuple[dict, list[str], float | None]:
    """Split the arguments into (grid {key: [values]}, overrides for experiments.run, memory_gb)."""
    grid, rest, memory_gb = {}, [], None
    for arg in argv:
        o = parse_argument(arg)
        key, value = o.key_or_group, o.value()
        if key == "memory_gb":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise BadInput(f"memory_gb={value!r} must be a positive number")
            memory_gb = float(value)
        elif isinstance(value, list):
            if key not in known_keys():  # a typo, not a key that cannot be swept
                raise BadInput(unknown_value("config key", repr(key), key, known_keys(), "keys"))
            if key not in HYPERPARAM_KEYS:
                near = closest(key, HYPERPARAM_KEYS)
                raise BadInput(f"{key!r} cannot be swept in one program (it is not a traced hyperparameter"
                     + (f"; did you mean {near}?" if near else "") + f"); sweepable: {', '.join(HYPERPARAM_KEYS)}")
            if not value or len(set(map(str, value))) != len(value):
                raise BadInput(f"{key}={value!r} must be a non-empty list of distinct values")
            grid[key] = [_number(key, v) for v in value]
        else:
            rest.append(arg)
    if not grid:
        raise BadInput("no grid given: name at least one hyperparameter with a list, e.g. eps1=[0.2,0.4]")
    return grid, rest, memory_gb


def _number(key, v):
    if isinstance(v, str) and v.strip().lower() in ("inf", ".inf", "+inf"):
        return float("inf")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadInput(f"{key}: {v!r} is not a number")
    return float(v)


def _resume_args(argv: list[str]) -> tuple[Path, dict, list[str]]:
    """``resume=SWEEP_DIR`` (alone, or with progress=): the directory, its sweep.json and the original
    arguments. One-line error, exit 2, otherwise."""
    sweep_dir, progress = resume_dir_arg(argv, "sweep", MANIFEST)
    if sweep_dir is None or not (sweep_dir / MANIFEST).is_file():
        raise BadInput(f"resume={str(sweep_dir)!r} is not a sweep directory (no {MANIFEST})")
    from gedisc_jax.reporting.sweep_report import SWEEP_CSV

    if (sweep_dir / SWEEP_CSV).is_file():
        raise BadInput(f"resume={str(sweep_dir)!r}: this sweep already finished ({SWEEP_CSV} exists); nothing to resume")
    try:
        manifest = json.loads((sweep_dir / MANIFEST).read_text())
        command = [a for a in manifest["command"] if not a.startswith("progress=")] + progress
        int(manifest["points_per_program"])
    except (ValueError, KeyError, TypeError) as e:
        raise BadInput(f"resume={str(sweep_dir)!r}: {sweep_dir / MANIFEST} is damaged ({e}); the sweep cannot be resumed")
    return sweep_dir, manifest, command


def sweep_main(argv: list[str], doc: str = "", usage: str = "") -> list[dict]:
    """``python -m experiments.sweep``: a fresh sweep from ``KEY=[...]`` grid axes and overrides, or
    ``resume=SWEEP_DIR``; every point's config is checked before anything compiles."""
    if any(a in ("-h", "--help") for a in argv):
        exit_with_help(doc + "\n" + usage)
    with exits_on_faults():
        sweep_dir = manifest = None
        if any(a.startswith("resume=") for a in argv):
            sweep_dir, manifest, argv = _resume_args(argv)
        grid, rest, memory_gb = parse_grid(argv)
        cfg, hp, run_opts, flat = resolve(rest)
        with faults.StopSignals(run_opts["preempt_checkpoint"]) as stop:
            return sweep_into_directory(argv, grid, memory_gb, cfg, hp, run_opts, flat, sweep_dir, manifest, stop)
