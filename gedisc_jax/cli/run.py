"""``python -m experiments.run``: a fresh run from ``key=value`` overrides, or ``resume=RUN_DIR``."""
from __future__ import annotations

from gedisc_jax import faults
from gedisc_jax.faults import BadInput
from gedisc_jax.host.training import train_and_write

from .arguments import choices_text, load_for_resume, resolve
from .process import exit_with_help, exits_on_faults


def run_main(argv: list[str], doc: str = "", usage: str = "") -> dict:
    if any(a in ("-h", "--help") for a in argv):
        exit_with_help(doc + "\n" + choices_text() + "\n\n" + usage)
    with exits_on_faults():
        if any(a.startswith("resume=") for a in argv):
            cfg, hp, run_opts, flat, run_dir = load_for_resume(argv)
            with faults.StopSignals(run_opts["preempt_checkpoint"]) as stop:
                return train_and_write(cfg, hp, run_opts, flat, resume_dir=run_dir, stop=stop)
        cfg, hp, run_opts, flat = resolve(argv)
        if run_opts["resume"] is not None:
            raise BadInput("resume= must be given on the command line")
        with faults.StopSignals(run_opts["preempt_checkpoint"]) as stop:
            return train_and_write(cfg, hp, run_opts, flat, stop=stop)
