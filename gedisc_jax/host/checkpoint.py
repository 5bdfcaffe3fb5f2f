"""Checkpoints of a whole run for exact resume (orbax-checkpoint).

A checkpoint holds everything the rest of the run depends on: the vmapped train state (network params,
optimiser state, normaliser statistics, env state, replay buffer, α_IS, RNG keys, iteration counter) and
the logs so far (eval returns and per-iteration metrics), so a resumed run recomputes nothing and its
results are bit-identical to an uninterrupted run with the same seed — for envs stepped inside JAX. A
host-stepped env's engine (gym/, atari/) lives in the process, outside the state: a resume resets its
envs afresh (``runner.CompiledRun.fresh_envs``), so that run goes on but is not exact. Saves are atomic
(orbax writes into a temporary directory and renames it) and only the last ``keep`` are kept.

Once orbax has finished a save, the SHA256 of every file of the step is written to its SHA256SUMS; a
step without it, or whose files no longer match it (a truncated or bit-flipped file), or that orbax
cannot read back is skipped on resume with a one-line warning, and the newest good one is restored.
The state's run axis is padded to a multiple of the device count (runner.padded_runs); a checkpoint saved
with another device count is read whole and padded anew, so a run resumes on any number of devices.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np

from gedisc_jax import faults

CHECKPOINT_DIR = "checkpoints"
MANIFEST = "SHA256SUMS"  # in every checkpoints/<n>/, written once the save is complete (`sha256sum -c` format)
DAMAGED_DIR = "checkpoints_damaged"  # damaged checkpoints newer than the one a resume restored are moved here


class CheckpointError(faults.Fault, RuntimeError):
    """A checkpoint directory that cannot be used (one-line message)."""


class NoUsableCheckpoint(CheckpointError):
    """Resume found no checkpoint that reads back whole."""

    exit_code = 2


def step_numbers(directory: Path) -> list[int]:
    """The steps (chunk numbers) of a run's checkpoints/ directory, newest first."""
    return sorted((int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()),
                  reverse=True) if directory.is_dir() else []


def newest_complete(directory: Path) -> int | None:
    """The newest step of a checkpoints/ directory whose save completed (it has its SHA256SUMS), else None."""
    return next((s for s in step_numbers(directory) if (directory / str(s) / MANIFEST).is_file()), None)


def _files(step_dir: Path) -> list[Path]:
    return sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(step_dir: Path) -> None:
    """SHA256SUMS of every file of a finished checkpoint, written atomically: its presence is what
    marks the checkpoint as complete."""
    lines = [f"{_sha256(p)}  {p.relative_to(step_dir).as_posix()}\n" for p in _files(step_dir)]
    faults.atomic_write(step_dir / MANIFEST, "".join(lines))


def verify(step_dir: Path) -> str | None:
    """None if every file listed in the checkpoint's SHA256SUMS is there with its checksum; else why not."""
    manifest = step_dir / MANIFEST
    try:
        text = manifest.read_text()
    except FileNotFoundError:
        return f"it has no {MANIFEST} (its save did not complete)"
    except OSError as e:
        return f"{manifest} cannot be read: {faults.os_error_text(e)}"
    listed = 0
    for line in text.splitlines():
        m = re.fullmatch(r"([0-9a-f]{64})  (.+)", line)
        if m is None:
            return f"{MANIFEST} is malformed"
        digest, name = m.groups()
        path = step_dir / name
        try:
            if _sha256(path) != digest:
                return f"{name} does not match its checksum"
        except FileNotFoundError:
            return f"{name} is missing"
        except OSError as e:
            return f"{name} cannot be read: {faults.os_error_text(e)}"
        listed += 1
    return None if listed else f"{MANIFEST} lists no files"


def _io_error(error: BaseException) -> bool:
    """Whether an exception from orbax / tensorstore is an I/O failure (not a bug to show in full)."""
    text = " ".join(str(e) for e in faults._chain(error))
    return (any(isinstance(e, OSError) for e in faults._chain(error))
            or re.search(r"os_error_code|RESOURCE_EXHAUSTED|PERMISSION_DENIED|DATA_LOSS|UNAVAILABLE|OUT_OF_RANGE|"
                         r"NOT_FOUND|Event loop is closed", text) is not None)


@contextlib.contextmanager
def _quiet_orbax():
    """orbax logs a failing write or read from each of its threads, with tracebacks (absl → logging):
    the caller reports it in one line instead."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        logger.setLevel(level)


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _nonempty_leaves(tree) -> dict:
    """The leaves of ``tree`` with elements, keyed by their position (orbax cannot save zero-size arrays,
    which MJX states hold, e.g. a model without actuators' activations)."""
    import jax

    return {str(i): x for i, x in enumerate(jax.tree_util.tree_leaves(tree)) if x.size > 0}


def _rebuild(abstract, saved: dict):
    """The inverse of ``_nonempty_leaves`` given the abstract tree (zero-size leaves recreated)."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree_util.tree_flatten(abstract)
    out = [saved[str(i)] if a.size > 0 else jax.device_put(jnp.zeros(a.shape, a.dtype), a.sharding)
           for i, a in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(treedef, out)


def _replicated(abstract, rows: int):
    """``abstract`` with ``rows`` on its run axis, whole on every device of its mesh (a checkpoint saved at
    another padding is read this way, then laid out by ``_repadded``)."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    sharding = getattr(abstract, "sharding", None)
    whole = NamedSharding(sharding.mesh, PartitionSpec()) if isinstance(sharding, NamedSharding) else sharding
    return jax.ShapeDtypeStruct((rows,) + tuple(abstract.shape[1:]), abstract.dtype, sharding=whole)


def _repadded(saved, abstract, runs: int):
    """A saved leaf [saved padding, ...] → ``abstract``'s padding and sharding. Padding rows repeat the real
    runs cyclically (runner.CompiledRun.pad), so the first ``runs`` rows are the runs, whatever the padding."""
    import jax

    whole = saved.addressable_data(0) if hasattr(saved, "addressable_data") else saved  # each device holds it all
    rows = np.asarray(whole)[:runs]
    rows = rows[np.arange(abstract.shape[0]) % runs]
    return jax.make_array_from_callback(rows.shape, abstract.sharding, lambda index: rows[index])


class Checkpoints:
    """``run_dir/checkpoints/<chunk>``: one step per saved chunk (0-based index of the last chunk done).

    A step counts as saved once its SHA256SUMS is written after orbax's save; ``restore`` verifies the
    checksums and reads the step back, falling back to older steps (each skipped one named in a warning)."""

    def __init__(self, run_dir: str | os.PathLike, every_iterations: int, iterations_per_chunk: int, keep: int = 2,
                 warn=_warn):
        import orbax.checkpoint as ocp

        self.every, self.per_chunk, self.keep, self.warn = every_iterations, iterations_per_chunk, keep, warn
        self.run_dir = Path(run_dir).resolve()
        self.directory = self.run_dir / CHECKPOINT_DIR
        self.last_saved: int | None = None
        self._checked: dict[int, str | None] = {}  # step -> None (verified) or why it is not usable
        # tmp directories are what a killed save leaves: cleaned when the manager starts
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False,
                                               cleanup_tmp_directories=True)
        try:
            with _quiet_orbax():
                self._manager = ocp.CheckpointManager(self.directory, options=options)
        except OSError as e:
            raise CheckpointError(f"cannot use {self.directory} for checkpoints: {faults.os_error_text(e)}") from e

    def due(self, chunk: int) -> bool:
        """Whether chunk ``chunk`` (0-based) ends past a multiple of ``every_iterations`` not yet saved."""
        if self.every <= 0:
            return False
        done, before = (chunk + 1) * self.per_chunk, chunk * self.per_chunk
        return done // self.every > before // self.every

    def step_dir(self, chunk: int) -> Path:
        return self.directory / str(chunk)

    def describe(self, chunk: int) -> str:
        return f"{self.step_dir(chunk)} (iteration {(chunk + 1) * self.per_chunk})"

    def save(self, chunk: int, state, evals: list[np.ndarray], metrics: list[dict]) -> None:
        """Save and checksum chunk ``chunk``; a failed write raises ``faults.WriteFailed`` naming the path and
        the OS error, after removing what it had written (the earlier checkpoints stay as they were)."""
        import jax
        import orbax.checkpoint as ocp

        logs = {"evals": np.concatenate(evals, axis=1),
                "metrics": {k: np.concatenate([m[k] for m in metrics], axis=1) for k in metrics[0]}}
        path = self.step_dir(chunk)
        try:
            with _quiet_orbax():
                self._manager.save(chunk, args=ocp.args.Composite(
                    state=ocp.args.StandardSave(_nonempty_leaves(state)), logs=ocp.args.StandardSave(logs)))
                self._manager.wait_until_finished()
            if jax.process_index() == 0:
                write_manifest(path)
            if jax.process_count() > 1:
                from jax.experimental import multihost_utils

                multihost_utils.sync_global_devices(f"gedisc_jax checkpoint {chunk} manifest")
        except Exception as e:
            if not _io_error(e):
                raise
            for tmp in self.directory.glob(f"{chunk}.orbax-checkpoint-tmp*"):
                shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, faults.WriteFailed):
                raise
            raise faults.WriteFailed(path, e) from e
        self.last_saved = chunk
        self._checked[chunk] = None

    def steps(self) -> list[int]:
        """Every step on disk, newest first."""
        return step_numbers(self.directory)

    def latest(self) -> int | None:
        """The newest checkpoint whose save completed (it has its SHA256SUMS)."""
        return newest_complete(self.directory)

    def usable_steps(self) -> list[int]:
        """Steps whose files match their checksums, newest first; each other step is named once in a warning."""
        good = []
        for step in self.steps():
            if step not in self._checked:
                self._checked[step] = verify(self.step_dir(step))
                if self._checked[step] is not None:
                    self.warn(f"checkpoint {self.step_dir(step)} is damaged ({self._checked[step]}); skipped")
            if self._checked[step] is None:
                good.append(step)
        return good

    def _none_usable(self) -> NoUsableCheckpoint:
        why = "; ".join(f"{s}: {self._checked[s]}" for s in sorted(self._checked, reverse=True)
                        if self._checked[s] is not None)
        return NoUsableCheckpoint(f"no usable checkpoint under {self.directory} ({why or 'none saved'}); "
                                  f"the run cannot be resumed: start it again")

    def restore(self, abstract_state, chunk: int | None = None):
        """(chunk, state, evals [runs, n], metrics {name: [runs, iterations]}) of the newest checkpoint that
        reads back whole (or of ``chunk``), the state placed with the shardings of ``abstract_state``.
        Damaged steps newer than the one restored are moved to RUN_DIR/checkpoints_damaged/, so that the
        resumed run saves its own in their place. None usable: ``NoUsableCheckpoint``."""
        import orbax.checkpoint as ocp

        candidates = self.usable_steps() if chunk is None else [chunk]
        for step in candidates:
            try:
                with _quiet_orbax():
                    saved_rows = self._saved_rows(step)
                    target = _nonempty_leaves(abstract_state)
                    rows = next(iter(target.values())).shape[0] if target else saved_rows
                    if saved_rows != rows:  # saved on another device count: read whole, then lay out anew
                        target = {k: _replicated(a, saved_rows) for k, a in target.items()}
                    restored = self._manager.restore(step, args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target), logs=ocp.args.StandardRestore()))
                    saved_state = restored["state"]
                    if saved_rows != rows:
                        runs = np.asarray(restored["logs"]["evals"]).shape[0]
                        saved_state = {k: _repadded(saved_state[k], a, runs)
                                       for k, a in _nonempty_leaves(abstract_state).items()}
            except Exception as e:
                if not _io_error(e) and not isinstance(e, (ValueError, KeyError)):
                    raise
                self._checked[step] = f"it cannot be read back: {faults.os_error_text(e)}"
                self.warn(f"checkpoint {self.step_dir(step)} is damaged ({self._checked[step]}); skipped")
                continue
            self._set_aside(newer_than=step)
            logs = restored["logs"]
            state = _rebuild(abstract_state, saved_state)
            return step, state, np.asarray(logs["evals"]), {k: np.asarray(v) for k, v in logs["metrics"].items()}
        raise self._none_usable()

    def _saved_rows(self, step: int) -> int | None:
        """The run axis of step ``step``'s state as saved (padded to that process's device count)."""
        import jax
        import orbax.checkpoint as ocp

        # the manager knows an item's metadata only once it has saved or restored it: read the step's own
        tree = ocp.StandardCheckpointHandler().metadata(self.step_dir(step) / "state").tree
        shapes = [m.shape for m in jax.tree_util.tree_leaves(tree, is_leaf=lambda m: hasattr(m, "shape")) if m.shape]
        return shapes[0][0] if shapes else None

    def _set_aside(self, newer_than: int) -> None:
        import jax

        newer = [s for s in self.steps() if s > newer_than]
        if newer and jax.process_index() == 0:
            target_dir = self.run_dir / DAMAGED_DIR
            for step in newer:
                target = target_dir / str(step)
                i = 0
                while target.exists():
                    i += 1
                    target = target_dir / f"{step}.{i}"
                try:
                    target_dir.mkdir(exist_ok=True)
                    os.replace(self.step_dir(step), target)
                except OSError as e:
                    raise CheckpointError(f"cannot move the damaged checkpoint {self.step_dir(step)} aside to "
                                          f"{target}: {faults.os_error_text(e)}") from e
                self.warn(f"moved the damaged checkpoint {self.step_dir(step)} to {target}")
        if newer:
            if jax.process_count() > 1:
                from jax.experimental import multihost_utils

                multihost_utils.sync_global_devices("gedisc_jax checkpoints set aside")
            self._manager.reload()

    def close(self) -> None:
        try:
            with _quiet_orbax():
                self._manager.close()
        except Exception:  # after a failed write; nothing more to save
            pass
