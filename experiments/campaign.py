"""Run the programs of a plan that have no finished result yet, within a time budget, then pack the results.

    python -m experiments.campaign PLAN.yaml budget_s=540
    python -m experiments.campaign experiments/plans/paper-1M.yaml budget_s=540 results=docs/results/2026-12-16-paper-1M pack=$OUT
    python -m experiments.campaign PLAN.yaml dry_run=true          # what would run, nothing started

A plan is a YAML file: a list of programs, or a mapping with ``results:`` (the default results directory)
and ``programs:`` (that list). Each program is one ``experiments.compare`` or ``experiments.sweep``
invocation:

    results: docs/results/2026-12-16-paper-1M
    programs:
      - name: humanoid_gedisc          # unique; its results go to RESULTS/humanoid_gedisc/
        module: compare                # compare (default) | sweep
        args: [env=humanoid, algo=gedisc, seeds=5]
        estimate_s: 420                # expected wall time, compile included

Rules, so that one call of at most ``budget_s`` seconds (e.g. a 10-minute device command) can follow another:
- a program with a finished result (RESULTS/<name>/DONE.json, written when it exited 0 with its complete
  output) is never run again;
- programs run in plan order, ``parallel`` at a time (default 1; on one GPU several small programs share the
  card well, then give each the estimate it has when run that many at a time); one whose estimate does not
  fit the time left (minus ``reserve_s`` for packing) is not started, and later, shorter ones may still be;
- a running program is cut (SIGTERM to its process group, SIGKILL 10 s later) only when it reaches the
  reserve, as a last resort; it is recorded as unfinished, its partial directory kept for its curves and
  moved aside (RESULTS/_unfinished/<name>_<n>/) when the program is next started, from scratch; the next
  estimate of a cut program is at least 1.25 × the time it had run;
- at the end RESULTS/campaign.json (every program's status and attempts) and campaign.md are written, the
  finished comparisons are reported together (RESULTS/report/, ``experiments.plot``), and RESULTS is packed
  into one tarball without checkpoints: PACK/<results dir name>.tgz (``pack=``, default $OUT if set, else
  RESULTS' parent).
"""
from __future__ import annotations

import sys

from gedisc_jax.host.campaign import USAGE, campaign_main


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__ + "\n" + USAGE)
        raise SystemExit(0)
    return campaign_main(argv)


if __name__ == "__main__":
    main()
