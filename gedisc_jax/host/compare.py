"""``experiments.compare``'s work: algorithms (or an ablation's variants) over envs and seeds, each
(env, label) one program over all seeds trained into a sub-directory of one comparison directory
(``cli.train_and_write``), then the report of them all (``reporting.report``). ``plan`` parses the
command line and checks every program's config before anything compiles; a comparison directory's
comparison.json (``report.MANIFEST``) records the command, the programs and those finished, so that
``resume=COMPARE_DIR`` continues where it stopped."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.config import ALGOS, CONF_DIR
from gedisc_jax.core.algorithms import ALGORITHMS
from gedisc_jax.envs.registry import ENV_LISTS, ENV_NAMES
from gedisc_jax.host.cli import check_overrides, fail, resolve, resume_dir_arg, train_and_write, unknown_value
from gedisc_jax.host.startup import join_processes
from gedisc_jax.reporting.console import comparison_header, print_comparison, program_kept_line, program_wall_line
from gedisc_jax.reporting.results import SUMMARY_FILE

_CLIPS = ("0.2", "0.4", "0.8", "inf")
# preset -> [(label, overrides)]: each variant is one program; labels name the curves and table rows.
ABLATIONS: dict[str, list[tuple[str, list[str]]]] = {
    "first_clip": [(f"eps1={e}", ["eps2=inf", f"eps1={e}"]) for e in _CLIPS],
    "second_clip": [(f"eps2={e}", ["eps1=inf", f"eps2={e}"]) for e in _CLIPS],
    "eps_b": [(f"eps_b={e}", [f"eps_b={e}"]) for e in ("0", "0.2", "0.4", "0.45", "0.5")],
    "alpha": [("alpha_IS=0", ["is_penalty=false"]), ("alpha_IS adaptive", ["is_penalty=true"])],
}
OWN_KEYS = ("envs", "algos", "ablation", "env", "algo")  # read here; every other key goes to experiments.run


@dataclasses.dataclass
class Program:
    env: str
    label: str
    algo: str
    overrides: list[str]
    cfg: object
    hp: object
    run_opts: dict
    flat: dict

    @property
    def name(self) -> str:  # its run directory's prefix
        base = f"{self.env}_{self.algo}"
        return base if self.label == self.algo else f"{base}_{re.sub(r'[^A-Za-z0-9._-]+', '-', self.label)}"


@dataclasses.dataclass
class Plan:
    programs: list[Program]
    envs: list[str]
    labels: list[str]
    ablation: str | None
    reference: str | None  # the t-tests compare it against every other label
    title: str


def _names(key: str, value, valid) -> list[str]:
    values = value if isinstance(value, list) else [value]
    if key in ("env", "envs"):  # a list name such as atari49 stands for its envs
        values = [e for v in values for e in (ENV_LISTS.get(v, [v]) if isinstance(v, str) else [v])]
    if not values:
        fail(f"{key}=[] is empty; choose from: {', '.join(valid)}")
    for v in values:
        if not isinstance(v, str) or v not in valid:
            shown = f"{key}={v!r}" if not isinstance(value, list) else f"{v!r} in {key}="
            what, listed = ("env", "envs") if key in ("env", "envs") else ("algorithm", "algorithms")
            fail(unknown_value(what, shown, v, list(valid), listed))
    return list(dict.fromkeys(values))


def _one_of(own: dict, single: str, plural: str, valid) -> list[str] | None:
    """The names given as ``single=x`` or ``plural=[x,y]`` (None if neither), checked against ``valid``."""
    if single in own and plural in own:
        fail(f"give {single}= or {plural}=, not both")
    key = plural if plural in own else single
    return _names(key, own[key], valid) if key in own else None


def plan(argv: list[str]) -> Plan:
    """Parse the command line and resolve every program's config (one-line error, exit 2, on the first
    bad one). Compiles nothing and writes nothing."""
    from omegaconf import OmegaConf

    parsed = check_overrides(argv, own=OWN_KEYS)  # each argument parsed, its key and names checked
    own, rest = {}, []
    for o in parsed:
        key = o.key_or_group
        if key in OWN_KEYS and not (o.package or o.is_add() or o.is_delete()):
            if key in own:
                fail(f"{key}= is given twice")
            if o.is_sweep_override():
                fail(f"{o.input_line!r} is a sweep; give a list instead, e.g. {key}=[a,b]")
            own[key] = o.value()
        else:
            rest.append(o)
    envs = _one_of(own, "env", "envs", list(ENV_NAMES)) or [OmegaConf.load(CONF_DIR / "config.yaml").env]

    ablation = own.get("ablation")
    if ablation is None:
        # by default the algorithms that run on any env: ACER (discrete only) only by name
        algos = _one_of(own, "algo", "algos", ALGOS) or [a for a in ALGOS if not ALGORITHMS[a].discrete_only]
        variants = [(a, a, []) for a in algos]  # (label, algo, overrides)
        reference = "gedisc" if "gedisc" in algos else None
        title = f"{' vs '.join(algos)} on {', '.join(envs)}"
    else:
        if not isinstance(ablation, str) or ablation not in ABLATIONS:
            fail(unknown_value("ablation", f"ablation={ablation!r}", ablation, list(ABLATIONS), "ablations"))
        if "algos" in own:
            fail(f"ablation={ablation} varies one algorithm; give algo=NAME, not algos=")
        if isinstance(own.get("algo"), list):
            fail(f"ablation={ablation} varies one algorithm; give algo=NAME, not a list")
        (algo,) = _names("algo", own.get("algo", "gedisc"), ALGOS)
        varied = {item.split("=", 1)[0] for _, overrides in ABLATIONS[ablation] for item in overrides}
        for o in rest:
            if o.key_or_group in varied:
                fail(f"ablation={ablation} sets {o.key_or_group}; drop {o.input_line}")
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
        fail(f"resume={str(cmp_dir)!r} is not a comparison directory (no {MANIFEST})")
    try:
        manifest = json.loads((cmp_dir / MANIFEST).read_text())
        command = manifest["command"][3:]
    except (ValueError, KeyError, TypeError) as e:
        fail(f"resume={str(cmp_dir)!r}: {cmp_dir / MANIFEST} is damaged ({e}); the comparison cannot be resumed")
    if len(manifest.get("runs", [])) == len(manifest.get("programs", [])) and (cmp_dir / "results.md").is_file():
        fail(f"resume={str(cmp_dir)!r}: this comparison already finished (results.md exists); nothing to resume")
    return cmp_dir, manifest, [a for a in command if not a.startswith("progress=")] + progress


def _finished(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return None


def compare_main(argv: list[str]) -> dict:
    """``python -m experiments.compare``: plan every program (a one-line error, exit 2, on the first bad
    one), then train them in turn and write the report; ``resume=COMPARE_DIR`` continues one."""
    with faults.reporting():
        resuming = any(a.startswith("resume=") for a in argv)
        if resuming:
            cmp_dir, manifest, argv = _resume_plan(argv)
        p = plan(argv)
        with faults.StopSignals(p.programs[0].run_opts["preempt_checkpoint"]):
            if not join_processes(p.programs[0].run_opts):  # another host of a distributed comparison:
                _follow(p, cmp_dir if resuming else None, manifest if resuming else None)
                return {}
            return _compare(p, argv, cmp_dir if resuming else None, manifest if resuming else None)


def _program_state(cmp_dir: Path | None, manifest: dict | None, i: int, q: Program) -> tuple[str, object]:
    """What a (resumed) comparison does with program ``i`` (1-based): ("done", summary) finished and
    recorded; ("recorded", summary) finished but not yet in the manifest; ("resume", run_dir) continue
    from its checkpoints; ("fresh", earlier run_dir or None) train it in a new directory."""
    if manifest is None:
        return "fresh", None
    done = {(r["env"], r["label"]): r for r in manifest.get("runs", [])}.get((q.env, q.label))
    if done is not None and (summary := _finished(cmp_dir / done["dir"])) is not None:
        return "done", summary
    name = manifest.get("started", {}).get(str(i))
    if name is None:
        return "fresh", None
    from gedisc_jax.host.checkpoint import CHECKPOINT_DIR

    run_dir = cmp_dir / name
    if (summary := _finished(run_dir)) is not None:
        return "recorded", summary
    return ("resume", run_dir) if (run_dir / CHECKPOINT_DIR).is_dir() else ("fresh", run_dir)


def _follow(p: Plan, cmp_dir: Path | None, manifest: dict | None) -> None:
    """A non-lead process: its share of each program process 0 trains (train_and_write's follower path,
    no files), making the same choices from the same files and asking for a stop at the same points."""
    from gedisc_jax.host.checkpoint import NoUsableCheckpoint

    for i, q in enumerate(p.programs, 1):
        kind, where = _program_state(cmp_dir, manifest, i, q)
        if kind in ("done", "recorded"):
            continue
        if (signum := faults.stop_requested()) is not None:
            raise faults.Interrupted(signum, 0, None, f"interrupted before program {i}")
        run = lambda resume_dir: train_and_write(q.cfg, q.hp, q.run_opts, q.flat, name=q.name,  # noqa: E731
                                                 label=q.label, resume_dir=resume_dir)
        try:
            run(where if kind == "resume" else None)
        except NoUsableCheckpoint:
            if kind != "resume":
                raise
            run(None)


def _compare(p: Plan, argv: list[str], cmp_dir: Path | None, manifest: dict | None) -> dict:
    from gedisc_jax.host.checkpoint import NoUsableCheckpoint
    from gedisc_jax.reporting.report import MANIFEST, load_runs, write_report
    from gedisc_jax.reporting.results import new_run_dir

    if cmp_dir is None:
        out = p.programs[0].run_opts["out"]
        try:
            cmp_dir = new_run_dir(out, "compare")
        except OSError as e:
            fail(f"cannot create a comparison directory under out={out!r}: {e.strerror or e}")
        manifest = {
            "command": ["python", "-m", "experiments.compare", *argv],
            "title": p.title, "envs": p.envs, "labels": p.labels, "ablation": p.ablation,
            "row_name": "algorithm" if p.ablation is None else "variant", "reference": p.reference,
            "seeds": p.programs[0].run_opts["seeds"],
            "programs": [{"env": q.env, "label": q.label, "algo": q.algo, "overrides": q.overrides}
                         for q in p.programs],
            "runs": [],  # appended as each program finishes: what experiments.plot reads
            "started": {},  # program index -> its run directory, once it has one (what resume= continues)
        }
    resume_cmd = f"python -m experiments.compare resume={cmp_dir}"

    def save_manifest():
        faults.atomic_write(cmp_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n", site="comparison.json")

    try:
        save_manifest()
    except faults.WriteFailed as e:
        raise faults.Fault(f"{e}; nothing was trained yet: free some space and start the comparison again") from None
    n = len(p.programs)
    print(comparison_header(p.title, n, manifest["seeds"], cmp_dir), flush=True)
    started = manifest.setdefault("started", {})
    decided = [_program_state(cmp_dir, manifest, i, q) for i, q in enumerate(p.programs, 1)]  # before any change
    summaries = []
    for i, q in enumerate(p.programs, 1):
        where = f"[{i}/{n}] {q.label} on {q.env}"
        kind, known = decided[i - 1]
        if kind == "done":
            print(program_kept_line(where, Path(known["run_dir"]).name), flush=True)
            summaries.append(known)
            continue
        if kind != "recorded" and (signum := faults.stop_requested()) is not None:
            raise faults.Interrupted(signum, 0, None, f"interrupted before {where}; continue with: {resume_cmd}")
        print(f"\n{where}", flush=True)
        resume_dir = known if kind == "resume" else None
        if kind == "fresh" and known is not None:
            print(f"{where}: {known.name} has no checkpoint to continue from; starting the program again "
                  f"in a new directory", flush=True)

        def on_run_dir(d, i=i):
            started[str(i)] = Path(d).name
            save_manifest()

        try:
            summary = known if kind == "recorded" else None  # finished, but not yet recorded
            if summary is None:
                run = lambda resume_dir: train_and_write(  # noqa: E731
                    q.cfg, q.hp, {**q.run_opts, "out": str(cmp_dir)}, q.flat, name=q.name, label=q.label,
                    resume_dir=resume_dir, on_run_dir=on_run_dir, continue_with=resume_cmd)
                try:
                    summary = run(resume_dir)
                except NoUsableCheckpoint as e:
                    if resume_dir is None:
                        raise
                    print(f"{where}: {e}; starting the program again", flush=True)
                    summary = run(None)
            summaries.append(summary)
            manifest["runs"].append({"env": q.env, "label": q.label, "algo": q.algo,
                                     "dir": Path(summary["run_dir"]).name,
                                     "wall_s": summary["wall_s"], "compile_s": summary["compile_s"]})
            save_manifest()
        except faults.Interrupted as e:
            if e.checkpoint is None:  # no checkpoint of this program: it starts again, the finished ones stay
                raise faults.Interrupted(e.signum, e.iteration, None,
                                         f"{where}: interrupted at iteration {e.iteration} (no checkpoint saved: "
                                         f"checkpoint_every=0; this program starts again, the {i - 1} finished "
                                         f"ones are kept); continue with: {resume_cmd}") from None
            raise faults.Interrupted(e.signum, e.iteration, e.checkpoint, f"{where}: {e}") from None
        except faults.WriteFailed as e:  # comparison.json (train_and_write says what it keeps itself)
            raise faults.Fault(f"{where}: {e}; the {i - 1} finished programs are kept; free some space, then "
                               f"continue with: {resume_cmd}") from None
        except faults.Fault as e:
            e.args = (f"{where}: {e}",)
            raise
        print(program_wall_line(where, summary), flush=True)

    runs, info = load_runs([cmp_dir])
    try:
        markdown = write_report(cmp_dir, runs, **info)
    except faults.WriteFailed as e:
        raise faults.Fault(f"{e}; every program finished and is kept; free some space, then write the report "
                           f"with: python -m experiments.plot {cmp_dir}") from None
    print_comparison(markdown, manifest["runs"], cmp_dir)
    return {"dir": str(cmp_dir), "summaries": summaries, "markdown": markdown}
