"""``experiments.compare``'s work: algorithms (or an ablation's variants) over envs and seeds, each
(env, label) one program over all seeds trained into a sub-directory of one comparison directory
(``training.train_and_write``), then the report of them all (``reporting.report``). ``cli.compare.plan`` reads
the command line and checks every program's config before anything compiles; a comparison directory's
comparison.json (``report.MANIFEST``) records the command, the programs and those finished, so that
``resume=COMPARE_DIR`` continues where it stopped."""
from __future__ import annotations

import contextlib
import dataclasses
import json
import re
from pathlib import Path

from gedisc_jax import faults
from gedisc_jax.faults import BadInput
from gedisc_jax.host.training import train_and_write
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


def _finished(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return None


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


def follow(p: Plan, cmp_dir: Path | None, manifest: dict | None, stop: faults.StopSignals | None = None) -> None:
    """A non-lead process: its share of each program process 0 trains (train_and_write's follower path,
    no files), making the same choices from the same files and asking for a stop at the same points."""
    from gedisc_jax.host.checkpoint import NoUsableCheckpoint

    for i, q in enumerate(p.programs, 1):
        kind, where = _program_state(cmp_dir, manifest, i, q)
        if kind in ("done", "recorded"):
            continue
        if (signum := faults.stop_requested(stop)) is not None:
            raise faults.Interrupted(signum, 0, None, f"interrupted before program {i}")
        run = lambda resume_dir: train_and_write(q.cfg, q.hp, q.run_opts, q.flat, name=q.name,  # noqa: E731
                                                 label=q.label, resume_dir=resume_dir, stop=stop)
        try:
            run(where if kind == "resume" else None)
        except NoUsableCheckpoint:
            if kind != "resume":
                raise
            run(None)


def train_program(q: Program, cmp_dir: Path, resume_dir, where: str, on_run_dir, resume_cmd: str, stop) -> dict:
    """One program into the comparison directory (``training.train_and_write``), continued from ``resume_dir``
    when given; started again if that has no usable checkpoint. Returns its summary."""
    from gedisc_jax.host.checkpoint import NoUsableCheckpoint

    def run(resume_dir):
        return train_and_write(q.cfg, q.hp, {**q.run_opts, "out": str(cmp_dir)}, q.flat, name=q.name, label=q.label,
                               resume_dir=resume_dir, on_run_dir=on_run_dir, continue_with=resume_cmd, stop=stop)

    try:
        return run(resume_dir)
    except NoUsableCheckpoint as e:
        if resume_dir is None:
            raise
        print(f"{where}: {e}; starting the program again", flush=True)
        return run(None)


def report_comparison(cmp_dir: Path, manifest: dict, summaries: list[dict]) -> dict:
    """results.md, results.csv and the figures of the finished comparison, then its closing lines."""
    from gedisc_jax.reporting.report import load_runs, write_report

    runs, info = load_runs([cmp_dir])
    try:
        markdown = write_report(cmp_dir, runs, **info)
    except faults.WriteFailed as e:
        raise faults.Fault(f"{e}; every program finished and is kept; free some space, then write the report "
                           f"with: python -m experiments.plot {cmp_dir}") from None
    print_comparison(markdown, manifest["runs"], cmp_dir)
    return {"dir": str(cmp_dir), "summaries": summaries, "markdown": markdown}


@contextlib.contextmanager
def program_faults(where: str, finished: int, resume_cmd: str):
    """A fault of one program (``where``: which) as its one line: what is kept (``finished`` programs before it)
    and how to continue; a bad input as it is."""
    try:
        yield
    except faults.Interrupted as e:
        if e.checkpoint is None:  # no checkpoint of this program: it starts again, the finished ones stay
            raise faults.Interrupted(e.signum, e.iteration, None,
                                     f"{where}: interrupted at iteration {e.iteration} (no checkpoint saved: "
                                     f"checkpoint_every=0; this program starts again, the {finished} finished "
                                     f"ones are kept); continue with: {resume_cmd}") from None
        raise faults.Interrupted(e.signum, e.iteration, e.checkpoint, f"{where}: {e}") from None
    except faults.WriteFailed as e:  # comparison.json (train_and_write says what it keeps itself)
        raise faults.Fault(f"{where}: {e}; the {finished} finished programs are kept; free some space, then "
                           f"continue with: {resume_cmd}") from None
    except BadInput:
        raise
    except faults.Fault as e:
        e.args = (f"{where}: {e}",)
        raise


def new_comparison(p: Plan, argv: list[str]) -> tuple[Path, dict]:
    """A new comparison directory and its manifest (written by ``compare``): the command, the programs, the runs
    finished and started."""
    from gedisc_jax.reporting.results import new_run_dir

    out = p.programs[0].run_opts["out"]
    try:
        cmp_dir = new_run_dir(out, "compare")
    except OSError as e:
        raise BadInput(f"cannot create a comparison directory under out={out!r}: {e.strerror or e}")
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
    return cmp_dir, manifest


def compare(p: Plan, argv: list[str], cmp_dir: Path | None, manifest: dict | None,
            stop: faults.StopSignals | None = None) -> dict:
    """Train the programs of ``p`` in turn into a new comparison directory, or into ``cmp_dir`` (resumed: its
    ``manifest``, comparison.json's content), recording each as it finishes; then the report of them all."""
    from gedisc_jax.reporting.report import MANIFEST

    if cmp_dir is None:
        cmp_dir, manifest = new_comparison(p, argv)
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
        if kind != "recorded" and (signum := faults.stop_requested(stop)) is not None:
            raise faults.Interrupted(signum, 0, None, f"interrupted before {where}; continue with: {resume_cmd}")
        print(f"\n{where}", flush=True)
        resume_dir = known if kind == "resume" else None
        if kind == "fresh" and known is not None:
            print(f"{where}: {known.name} has no checkpoint to continue from; starting the program again "
                  f"in a new directory", flush=True)

        def on_run_dir(d, i=i):
            started[str(i)] = Path(d).name
            save_manifest()

        with program_faults(where, i - 1, resume_cmd):
            summary = known if kind == "recorded" else None  # finished, but not yet recorded
            if summary is None:
                summary = train_program(q, cmp_dir, resume_dir, where, on_run_dir, resume_cmd, stop)
            summaries.append(summary)
            manifest["runs"].append({"env": q.env, "label": q.label, "algo": q.algo,
                                     "dir": Path(summary["run_dir"]).name,
                                     "wall_s": summary["wall_s"], "compile_s": summary["compile_s"]})
            save_manifest()
        print(program_wall_line(where, summary), flush=True)

    return report_comparison(cmp_dir, manifest, summaries)
