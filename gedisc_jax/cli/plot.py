"""``python -m experiments.plot``'s command line: run or comparison directories and ``out=DIR`` (or ``--out``);
the figures and tables are ``reporting.report``'s."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gedisc_jax.faults import BadInput

from .process import exits_on_bad_input


def plot_main(argv: list[str], doc: str = "") -> str:
    with exits_on_bad_input():
        return _plot(argv, doc)


def _plot(argv: list[str], doc: str) -> str:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", default=None, help="folder for the figures and tables (or out=DIR)")
    out_arg, rest = None, []
    for a in argv:  # out=DIR, as every other command writes it
        key, eq, value = a.partition("=")
        if eq and key == "out":
            out_arg = value
        elif eq and not a.startswith("-") and not Path(a).exists():
            raise BadInput(f"unknown argument {a!r}: experiments.plot takes run or comparison directories and out=DIR "
                 f"(python -m experiments.plot RUN_DIR [RUN_DIR ...] [out=DIR])")
        else:
            rest.append(a)
    args = parser.parse_args(rest)
    if out_arg is not None:
        if args.out is not None:
            raise BadInput("give out=DIR or --out DIR, not both")
        args.out = out_arg

    from gedisc_jax.reporting.report import MANIFEST, ReportError, load_runs, write_report
    from gedisc_jax.reporting.results import CONFIG_FILE, new_run_dir

    try:
        runs, info = load_runs(args.run_dirs)
    except (ReportError, OSError, ValueError) as e:
        raise BadInput(str(e).splitlines()[0] if str(e) else repr(e)) from None
    first = Path(args.run_dirs[0])
    try:
        if args.out is not None:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
        elif len(args.run_dirs) == 1 and (first / MANIFEST).is_file():
            out = first
        else:  # next to the run directories given, or inside the one folder of runs given
            base = first if len(args.run_dirs) == 1 and not (first / CONFIG_FILE).is_file() else first.parent
            out = new_run_dir(base.resolve(), "report")
    except OSError as e:
        raise BadInput(f"cannot write the report: {e.strerror or e}") from None
    try:
        markdown = write_report(out, runs, **info)
    except OSError as e:  # faults.WriteFailed: the file and the OS error (a full disk); nothing half-written
        print(f"error: {e}; the runs are untouched: free some space and run this again", file=sys.stderr)
        raise SystemExit(1)
    print(markdown)
    print(f"report directory: {out}")
    return markdown
