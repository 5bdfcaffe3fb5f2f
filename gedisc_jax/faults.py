"""Faults a long run meets, turned into one line and an exit code: Ctrl-C and preemption (SIGINT /
SIGTERM: finish the chunk in flight, save a checkpoint, stop), a write that fails (a full disk: the path
and the OS error, nothing half-written) and, in ``checkpoint.py``, a damaged checkpoint (skipped).

Nothing here exits the process: a fault is an exception (``Fault``; a bad input ``BadInput``), which the command
line (``gedisc_jax.cli``) prints as its one line and turns into the exit code. A command trains under
``StopSignals`` and passes it into the run (``stop=``), which asks it after each chunk and raises
``interrupt(...)``.
"""
from __future__ import annotations

import os
import re
import signal
import sys
import threading
from pathlib import Path

SIGNAL_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


class Fault(Exception):
    """A fault the user is told about in one line (``prefix + str(e)``); ``exit_code`` is the process's."""

    exit_code = 1
    prefix = "error: "


class BadInput(Fault):
    """A bad command-line value: one line naming it and the valid choices (or the closest one), exit code 2."""

    exit_code = 2


class WriteFailed(Fault, OSError):
    """Writing ``path`` failed with an OS error (ENOSPC, EDQUOT, EIO, …)."""

    def __init__(self, path, error: BaseException):
        self.path, self.error = Path(path), error
        self.errno = os_errno(error)
        Fault.__init__(self, f"writing {self.path} failed: {os_error_text(error)}")


class Interrupted(Fault):
    """The run stopped on SIGINT / SIGTERM after a whole chunk. ``checkpoint``: the checkpoint directory
    saved for it (None: none saved). Exit code 128 + the signal's number (130, 143)."""

    prefix = ""

    def __init__(self, signum: int, iteration: int, checkpoint: Path | None, message: str = ""):
        self.signum, self.iteration, self.checkpoint = signum, iteration, checkpoint
        self.exit_code = 128 + int(signum)
        Fault.__init__(self, message or f"interrupted at iteration {iteration}")


def os_error_text(error: BaseException) -> str:
    """``No space left on device [Errno 28]`` from an OSError or from the messages tensorstore and orbax
    raise (``... No space left on device [os_error_code='28']``); else the error's first line."""
    for e in _chain(error):
        if isinstance(e, OSError) and e.errno:
            return f"{e.strerror or os.strerror(e.errno)} [Errno {e.errno}]"
    for e in _chain(error):
        m = re.search(r"os_error_code='?(\d+)", str(e))
        if m:
            code = int(m.group(1))
            return f"{os.strerror(code)} [Errno {code}]"
    # tensorstore's own status (OUT_OF_RANGE: Error reading ...) is the deepest cause; orbax wraps it
    status = [e for e in _chain(error) if re.match(r"[A-Z][A-Z_]+: ", str(e))]
    first = (str(status[-1] if status else error).strip().splitlines() or [type(error).__name__])[0]
    return first if len(first) <= 300 else first[:300] + "…"


def os_errno(error: BaseException) -> int | None:
    """The OS error number of an OSError, or of a tensorstore / orbax message (``os_error_code='28'``)."""
    for e in _chain(error):
        if isinstance(e, OSError) and e.errno:
            return e.errno
    for e in _chain(error):
        m = re.search(r"os_error_code='?(\d+)", str(e))
        if m:
            return int(m.group(1))
    return None


def _chain(error):
    seen = []
    while error is not None and error not in seen:
        seen.append(error)
        error = error.__cause__ or error.__context__
    return seen


def atomic_write(path, data: str | bytes, site: str | None = None) -> None:
    """Write ``path`` whole or not at all: a temporary file in the same directory, then a rename (an
    earlier version of the file stays if the write fails). Raises WriteFailed. ``site``: the write's name
    (default the file's), which tests use to pick a write to fail (tests/helpers.py, ``fail_writes``)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _remove(tmp)
        raise WriteFailed(path, e) from e


def save_figure(fig, path, site: str | None = None, **kwargs) -> None:
    """``fig.savefig`` to a temporary file, renamed into place (no half-written figure). Raises WriteFailed."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        fig.savefig(tmp, **kwargs)
        os.replace(tmp, path)
    except OSError as e:
        _remove(tmp)
        raise WriteFailed(path, e) from e


def _remove(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


class AppendFile:
    """A log file written in whole records: ``append(text)`` writes all of ``text`` or, if the write fails
    (a full disk), cuts the file back to its previous length and raises WriteFailed, so the file never
    ends in half a row."""

    def __init__(self, path, site: str | None = None):
        self.path, self.site = Path(path), site or Path(path).name
        try:
            self._f = open(self.path, "wb", buffering=0)
        except OSError as e:
            raise WriteFailed(self.path, e) from e
        self.size = 0

    def append(self, text: str) -> None:
        encoded = text.encode()
        data = memoryview(encoded)
        try:
            while data:
                data = data[self._f.write(data):]
        except OSError as e:
            try:
                os.ftruncate(self._f.fileno(), self.size)  # needs no space
            except OSError:
                pass
            raise WriteFailed(self.path, e) from e
        self.size += len(encoded)

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            pass


# --- SIGINT / SIGTERM ---------------------------------------------------------------------------------

class SignalHandlers:
    """``with`` a subclass: its ``_handle(signum, frame)`` is the handler of SIGINT and SIGTERM while active
    (main thread only: elsewhere nothing is installed), the previous handlers restored after."""

    def __enter__(self):
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for s in SIGNAL_NAMES:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()


class StopSignals(SignalHandlers):
    """While active (``with StopSignals(): ...``, main thread only), the first SIGINT or SIGTERM asks the
    run to stop after the chunk in flight (``requested()``); it prints one line and restores the
    default actions, so that a second signal stops the process at once."""

    def __init__(self, preempt_checkpoint: bool = True):
        self.preempt_checkpoint = preempt_checkpoint
        self.signum: int | None = None
        self.checkpoint_factory = None  # () -> Checkpoints, for a SIGTERM save in a run without checkpoints

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
            for s in SIGNAL_NAMES:  # a second signal: the default action, at once
                signal.signal(s, signal.SIG_DFL)
            again = "a second Ctrl-C" if signum == signal.SIGINT else "a second SIGTERM"
            line = f"{SIGNAL_NAMES.get(signum, signum)}: stopping after the chunk in flight ({again} stops at once)"
            try:
                print(line, file=sys.stderr, flush=True)
            except RuntimeError:  # the signal came in the middle of another write to stderr
                os.write(2, (line + "\n").encode())

    def requested(self) -> int | None:
        """The signal received, agreed by every process of a distributed run (a collective: all processes
        ask after the same chunk)."""
        import jax

        if jax.process_count() == 1:
            return self.signum
        import numpy as np
        from jax.experimental import multihost_utils

        got = np.asarray(multihost_utils.process_allgather(np.int32(self.signum or 0)))
        return int(got.max()) or None


def stop_requested(stop: StopSignals | None) -> int | None:
    """The signal (SIGINT/SIGTERM) that asked the run in progress to stop, or None (also without ``stop``)."""
    return stop.requested() if stop is not None else None


def interrupt(chunk: int, iteration: int, checkpoints, state, evals, metrics, stop: StopSignals | None) -> Interrupted:
    """The runner's hook after chunk ``chunk`` (iterations done: ``iteration``) once a stop is requested:
    save a checkpoint of it (with checkpoints on; on SIGTERM also without, if ``preempt_checkpoint``),
    unless it was just saved, and return the ``Interrupted`` to raise."""
    signum = stop.requested() if stop is not None else signal.SIGINT
    if checkpoints is None and signum == signal.SIGTERM and stop.preempt_checkpoint and stop.checkpoint_factory:
        checkpoints = stop.checkpoint_factory()
        try:
            checkpoints.save(chunk, state, evals, metrics)
        finally:
            checkpoints.close()
        return Interrupted(signum, iteration, checkpoints.step_dir(chunk))
    saved = None
    if checkpoints is not None:
        if checkpoints.last_saved != chunk:
            checkpoints.save(chunk, state, evals, metrics)
        saved = checkpoints.step_dir(chunk)
    return Interrupted(signum, iteration, saved)
