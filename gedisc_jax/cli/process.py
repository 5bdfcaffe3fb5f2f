"""Ending a command's process: a fault (``faults.Fault``) becomes its one line on stderr and its exit code.
The only module of the project that raises ``SystemExit``."""
from __future__ import annotations

import os
import signal
import sys

from gedisc_jax.faults import BadInput, Fault


class exits_on_faults:
    """``with exits_on_faults(): ...`` in a command's ``main``: a ``Fault`` is printed as its one line on stderr
    and becomes ``SystemExit(exit_code)``. ``only``: the faults it handles (others pass through)."""

    def __init__(self, only: type = Fault):
        self.only = only

    def __enter__(self):
        return self

    def __exit__(self, kind, error, tb):
        if isinstance(error, self.only):
            print(f"{error.prefix}{error}", file=sys.stderr, flush=True)
            raise SystemExit(error.exit_code) from None
        return False


def exits_on_bad_input() -> exits_on_faults:
    return exits_on_faults(only=BadInput)


def exit_with_help(text: str) -> None:
    """``--help``: the text on stdout, exit code 0."""
    print(text)
    raise SystemExit(0)


def exit_with(code: int) -> None:
    raise SystemExit(code)


def run_command(main) -> None:
    """Run a command's ``main()`` as a process: a non-zero ``SystemExit`` (or a ``Fault``) ends it
    through ``os._exit`` once stdout/stderr are flushed, so that no background thread (orbax,
    tensorstore) prints a traceback while the interpreter shuts down. Its stderr goes through
    ``startup.filter_stderr`` (XLA's slow-compile alarm dropped)."""
    import atexit

    from gedisc_jax.host.startup import end_stderr_filter, filter_stderr

    filter_stderr()
    atexit.register(end_stderr_filter)
    try:
        main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if code == 0:
            raise
        if not isinstance(e.code, int):
            print(e.code, file=sys.stderr)
        _exit(code)
    except Fault as e:
        print(f"{e.prefix}{e}", file=sys.stderr)
        _exit(e.exit_code)
    except KeyboardInterrupt:  # before the run's handlers were installed: nothing was trained yet
        print("interrupted (SIGINT) before training started; nothing to continue", file=sys.stderr)
        _exit(128 + signal.SIGINT)


def _exit(code: int) -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    from gedisc_jax.host.startup import end_stderr_filter

    end_stderr_filter()
    os._exit(code)
