"""``python -m experiments.campaign``'s command line: the plan file, ``status`` and the campaign's own keys
(budget_s, results, pack, …). The work is ``host.campaign``'s."""
from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from gedisc_jax.faults import BadInput, Interrupted
from gedisc_jax.host.campaign import (RESERVE_S, CampaignBusy, campaign, git_committer, load_plan, pack, report,
                                      status_lines)

from .process import exit_with_help, exits_on_faults

USAGE = ("usage: python -m experiments.campaign PLAN.yaml [status] [budget_s=540] [results=DIR] [pack=DIR] "
         "[reserve_s=30] [parallel=1] [dry_run=false] [report=true] [commit=false] [same_commit=true] "
         "[only=[name,name]] [pack_checkpoints=false]")


def _parse(argv: list[str]) -> tuple[str, dict]:
    if not argv or "=" in argv[0]:
        raise BadInput("give the plan file first. " + USAGE)
    opts = {"budget_s": 540.0, "results": None, "pack": None, "reserve_s": RESERVE_S, "dry_run": False, "report": True,
            "parallel": 1, "commit": False, "status": False, "same_commit": True, "only": None,
            "pack_checkpoints": False}
    rest = argv[1:]
    if rest and rest[0] == "status":
        opts["status"], rest = True, rest[1:]
    for a in rest:
        key, sep, value = a.partition("=")
        if not sep or key not in opts:
            raise BadInput(f"unknown argument {a!r}; valid keys: {', '.join(opts)}")
        if key in ("budget_s", "reserve_s"):
            try:
                opts[key] = float(value)
            except ValueError:
                raise BadInput(f"{key}={value!r} must be a number of seconds")
            if opts[key] < 0 or (key == "budget_s" and opts[key] == 0):
                raise BadInput(f"{key}={value!r} must be positive")
        elif key == "parallel":
            if not value.isdigit() or int(value) < 1:
                raise BadInput(f"parallel={value!r} must be a positive integer")
            opts[key] = int(value)
        elif key in ("dry_run", "report", "commit", "same_commit", "pack_checkpoints"):
            if value.lower() not in ("true", "false"):
                raise BadInput(f"{key}={value!r} must be true or false")
            opts[key] = value.lower() == "true"
        elif key == "only":
            names = [n.strip() for n in value.strip().removeprefix("[").removesuffix("]").split(",") if n.strip()]
            if not names:
                raise BadInput(f"only={value!r} names no program; give only=[name,name]")
            opts[key] = names
        else:
            opts[key] = value
    return argv[0], opts


def _check_only(names: list[str] | None, programs) -> None:
    """Every name of ``only=`` is a program of the plan (else one line naming it, the closest and the choices)."""
    import difflib

    known = [p.name for p in programs]
    for name in names or []:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            raise BadInput(f"only: {name!r} is not a program of the plan" + (f" (closest: {close[0]!r})" if close else "")
                           + f"; its programs: {', '.join(known)}")


def campaign_main(argv: list[str], doc: str = "") -> dict:
    """``python -m experiments.campaign PLAN.yaml [key=value ...]``: run what fits of the plan, then report
    the finished comparisons and pack the results directory (not on a dry run)."""
    if any(a in ("-h", "--help") for a in argv):
        exit_with_help(doc + "\n" + USAGE)
    with exits_on_faults(only=(BadInput, Interrupted)):
        return _campaign_main(argv)


def _campaign_main(argv: list[str]) -> dict:
    t0 = time.monotonic()
    plan_path, opts = _parse(argv)
    programs, default_results = load_plan(plan_path)
    results = opts["results"] or default_results
    if not results:
        raise BadInput("no results directory: give results=DIR or set results: in the plan")
    results = Path(results)
    _check_only(opts["only"], programs)
    if opts["status"]:
        for line in status_lines(programs, results):
            print(line, flush=True)
        return {"results": str(results)}
    # the budget counts from the start of this command: what parsing took is already spent
    budget = opts["budget_s"] - (time.monotonic() - t0)
    on_finished = git_committer(f"campaign {Path(plan_path).stem}") if opts["commit"] else None
    try:
        state = campaign(programs, results, budget, opts["reserve_s"], opts["dry_run"], opts["parallel"],
                         on_finished=on_finished, same_commit=opts["same_commit"], only=opts["only"])
    except CampaignBusy as e:
        raise BadInput(str(e)) from None
    out = {"results": str(results), "state": state}
    if opts["dry_run"]:
        return out
    stopped = state["sessions"][-1].get("stopped")
    if opts["report"] and not stopped:  # within the reserve, leaving 10 s of it for the tarball
        left = opts["budget_s"] - (time.monotonic() - t0) - 10.0
        out["report"] = str(report(results, programs, left) or "")
    dest = Path(opts["pack"] or results.parent)
    out["tarball"] = str(pack(results, dest, checkpoints=opts["pack_checkpoints"]))
    recs = state["programs"]
    done = [p.name for p in programs if recs[p.name].get("status") == "finished"]
    if stopped:  # one line, the last, exit 128 + the signal's number (130, 143)
        sys.stdout.flush()
        left = state["sessions"][-1].get("stopped_programs", [])
        signum = signal.SIGINT if stopped == "SIGINT" else signal.SIGTERM
        raise Interrupted(signum, 0, None, f"[campaign] stopped by {stopped}: {len(done)}/{len(programs)} finished"
                          + (f"; {', '.join(left)} saved a checkpoint and will resume" if left else "")
                          + f"; continue with: python -m experiments.campaign {' '.join(argv)}")
    print(f"[campaign] {len(done)}/{len(programs)} finished; results {results}; tarball {out['tarball']}; "
          f"{time.monotonic() - t0:.0f} s of {opts['budget_s']:.0f}", flush=True)
    return out
