"""Run the programs of a plan that have no finished result yet, within a time budget, then pack the results.

    python -m experiments.campaign PLAN.yaml budget_s=540
    python -m experiments.campaign experiments/plans/paper-cpu.yaml budget_s=86400 commit=true   # in the background
    python -m experiments.campaign experiments/plans/paper-cpu.yaml status
    python -m experiments.campaign PLAN.yaml budget_s=540 results=runs/my-campaign pack=/tmp/packs
    python -m experiments.campaign PLAN.yaml dry_run=true          # what would run, nothing started
    python -m experiments.campaign PLAN.yaml budget_s=5400 only=[ant_ppo,hopper_geppo]   # just these now

A plan is a YAML file: a list of programs, or a mapping with ``results:`` (the default results directory)
and ``programs:`` (that list). Each program is one ``experiments.compare`` or ``experiments.sweep``
invocation:

    results: runs/my-campaign
    programs:
      - name: humanoid_gedisc          # unique; its results go to RESULTS/humanoid_gedisc/
        module: compare                # compare (default) | sweep
        args: [env=humanoid, algo=gedisc, seeds=5]
        estimate_s: 420                # expected wall time, compile included

Rules (docs/CAMPAIGNS.md has them whole), so that one call can follow another after any stop, even a
SIGKILL of every process:
- a program with a finished result (RESULTS/<name>/DONE.json, written when it exited 0 with its complete
  output) is never run again;
- a program with an unfinished comparison or sweep directory started with the same arguments is resumed
  from its checkpoints (``resume=``), never from zero; one whose arguments changed in the plan starts again,
  its old directory moved aside (RESULTS/_unfinished/<name>_<n>/); one that failed after making progress
  (e.g. a host env's worker died) is resumed once more in the same call;
- programs run in plan order, ``parallel`` at a time; one whose estimate (what is left of it) does not fit
  the time left (minus ``reserve_s``) is not started, later shorter ones may be; a running program is cut
  (SIGTERM, which saves a checkpoint after the chunk in flight; SIGKILL 10 s later) only at the reserve;
- SIGTERM or SIGINT to the campaign stops it: each running program saves a checkpoint after its chunk in
  flight and ends, its attempt is recorded as cut, RESULTS is packed (no report) and one line says how to
  continue (exit 143 / 130); a second signal stops the programs at once;
- a program still running from an earlier, killed campaign (RESULTS/<name>/RUNNING.pid) stops the campaign
  with one line: two processes never write one directory;
- each attempt records the commit of the code it ran; ``commit=true`` commits each finished program's files
  (no checkpoints: RESULTS/.gitignore) as soon as it ends;
- ``PLAN.yaml status`` prints per program: done / running / in progress (steps per seed its checkpoints
  hold) / not started, and the time left estimated from each program's own rate;
- at the end RESULTS/campaign.json and campaign.md are written, the finished comparisons are reported
  together (RESULTS/report/, ``experiments.plot``; ``report=false`` skips it), and RESULTS is packed into one
  tarball without checkpoints: PACK/<results dir name>.tgz (``pack=``, default RESULTS' parent).
"""
from __future__ import annotations

import sys

from gedisc_jax.cli.campaign import campaign_main
from gedisc_jax.cli.process import run_command


def main(argv: list[str] | None = None) -> dict:
    return campaign_main(sys.argv[1:] if argv is None else list(argv), __doc__)


if __name__ == "__main__":
    run_command(main)
