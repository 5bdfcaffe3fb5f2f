"""``python -m experiments.compare``'s command line: ``plan`` reads the arguments (envs, algorithms or an
ablation, every other key for experiments.run) and resolves every program's config before anything compiles;
``resume=COMPARE_DIR`` re-plans a comparison from its comparison.json. The work is ``host.compare``'s."""
from __future__ import annotations

import json
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.config import ALGOS, train_defaults
from gedisc_jax.core.algorithms import ALGORITHMS
from gedisc_jax.envs.registry import ENV_LISTS, ENV_NAMES
from gedisc_jax.faults import BadInput
from gedisc_jax.host.compare import ABLATIONS, Plan, Program, compare, follow
from gedisc_jax.host.startup import join_processes

from .arguments import check_overrides, resolve, resume_dir_arg, unknown_value
from .process import exit_with_help, exits_on_faults

OWN_KEYS = ("envs", "algos", "ablation", "env", "algo")  # read here; every other key goes to experiments.run


def _names(key: str, value, valid) -> list[str]:
    values = value if isinstance(value, list) else [value]
    if key in ("env", "envs"):  # a list name such as atari49 stands for its envs
        values = [e for v in values for e in (ENV_LISTS.get(v, [v]) if isinstance(v, str) else [v])]
    if not values:
        raise BadInput(f"{key}=[] is empty; choose from: {', '.join(valid)}")
    for v in values:
        if not isinstance(v, str) or v not in valid:
            shown = f"{key}={v!r}" if not isinstance(value, list) else f"{v!r} in {key}="
            what, listed = ("env", "envs") if key in ("env", "envs") else ("algorithm", "algorithms")
            raise BadInput(unknown_value(what, shown, v, list(valid), listed))
    return list(dict.fromkeys(values))


def _one_of(own: dict, single: str, plural: str, valid) -> list[str] | None:
    """The names given as ``single=x`` or ``plural=[x,y]`` (None if neither), checked against ``valid``."""
    if single in own and plural in own:
        raise BadInput(f"give {single}= or {plural}=, not both")
    key = plural if plural in own else single
    return _names(key, own[key], valid) if key in own else None


def plan(argv: list[str]) -> Plan:
    """Parse the command line and resolve every program's config (one-line error, exit 2, on the first
    bad one). Compiles nothing and writes nothing."""
    parsed = check_overrides(argv, own=OWN_KEYS)  # each argument parsed, its key and names checked
    own, rest = {}, []
    for o in parsed:
        key = o.key_or_group
        if key in OWN_KEYS and not (o.package or o.is_add() or o.is_delete()):
            if key in own:
                raise BadInput(f"{key}= is given twice")
            if o.is_sweep_override():
                raise BadInput(f"{o.input_line!r} is a sweep; give a list instead, e.g. {key}=[a,b]")
            own[key] = o.value()
        else:
            rest.append(o)
    envs = _one_of(own, "env", "envs", list(ENV_NAMES)) or [train_defaults()["env"]]

    ablation = own.get("ablation")
    if ablation is None:
        # by default the algorithms that run on any env: ACER (discrete only) only by name
        algos = _one_of(own, "algo", "algos", ALGOS) or [a for a in ALGOS if not ALGORITHMS[a].discrete_only]
        variants = [(a, a, []) for a in algos]  # (label, algo, overrides)
        reference = "gedisc" if "gedisc" in algos else None
        title = f"{' vs '.join(algos)} on {', '.join(envs)}"
    else:
        if not isinstance(ablation, str) or ablation not in ABLATIONS:
            raise BadInput(unknown_value("ablation", f"ablation={ablation!r}", ablation, list(ABLATIONS), "ablations"))
        if "algos" in own:
            raise BadInput(f"ablation={ablation} varies one algorithm; give algo=NAME, not algos=")
        if isinstance(own.get("algo"), list):
            raise BadInput(f"ablation={ablation} varies one algorithm; give algo=NAME, not a list")
        (algo,) = _names("algo", own.get("algo", "gedisc"), ALGOS)
        varied = {item.split("=", 1)[0] for _, overrides in ABLATIONS[ablation] for item in overrides}
        for o in rest:
            if o.key_or_group in varied:
                raise BadInput(f"ablation={ablation} sets {o.key_or_group}; drop {o.input_line}")
        variants = [(label, algo, list(overrides)) for label, overrides in ABLATIONS[ablation]]
        reference = None
        title = f"ablation {ablation} ({algo}) on {', '.join(envs)}"

    common = [o.input_line for o in rest]
    programs = []
    for env in envs:
        for label, algo, extra in variants:
            overrides = common + [f"env={env}", f"algo={algo}"] + extra
            cfg, hp, run_opts, flat = resolve(overrides)
            programs.append(Program(env, label, algo, overrides, cfg, hp, run_opts, flat))
    if ablation is not None:  # the variant that is the algorithm's default config, if one is, is the reference
        _, _, _, base = resolve(common + [f"env={envs[0]}", f"algo={variants[0][1]}"])
        reference = next((p.label for p in programs if p.env == envs[0] and p.flat == base), None)
    return Plan(programs, envs, [v[0] for v in variants], ablation, reference, title)


def _resume_plan(argv: list[str]) -> tuple[Path, dict, list[str]]:
    """``resume=COMPARE_DIR`` (alone, or with progress=): the comparison's directory, its manifest and
    the original arguments (re-planned exactly as the first time). One-line error, exit 2, otherwise."""
    from gedisc_jax.reporting.report import MANIFEST

    cmp_dir, progress = resume_dir_arg(argv, "comparison", MANIFEST)

    if cmp_dir is None or not (cmp_dir / MANIFEST).is_file():
        raise BadInput(f"resume={str(cmp_dir)!r} is not a comparison directory (no {MANIFEST})")
    try:
        manifest = json.loads((cmp_dir / MANIFEST).read_text())
        command = manifest["command"][3:]
    except (ValueError, KeyError, TypeError) as e:
        raise BadInput(f"resume={str(cmp_dir)!r}: {cmp_dir / MANIFEST} is damaged ({e}); the comparison cannot be resumed")
    if len(manifest.get("runs", [])) == len(manifest.get("programs", [])) and (cmp_dir / "results.md").is_file():
        raise BadInput(f"resume={str(cmp_dir)!r}: this comparison already finished (results.md exists); nothing to resume")
    return cmp_dir, manifest, [a for a in command if not a.startswith("progress=")] + progress


def compare_main(argv: list[str], doc: str = "", usage: str = "") -> dict:
    """``python -m experiments.compare``: plan every program (a one-line error, exit 2, on the first bad
    one), then train them in turn and write the report; ``resume=COMPARE_DIR`` continues one."""
    if any(a in ("-h", "--help") for a in argv):
        exit_with_help(doc + "\n" + usage)
    with exits_on_faults():
        resuming = any(a.startswith("resume=") for a in argv)
        if resuming:
            cmp_dir, manifest, argv = _resume_plan(argv)
        p = plan(argv)
        with faults.StopSignals(p.programs[0].run_opts["preempt_checkpoint"]) as stop:
            if not join_processes(p.programs[0].run_opts):  # another host of a distributed comparison:
                follow(p, cmp_dir if resuming else None, manifest if resuming else None, stop)
                return {}
            return compare(p, argv, cmp_dir if resuming else None, manifest if resuming else None, stop)
