"""A run's chunks: how many evaluation periods one call of the chunk program covers, and how much of a run
its newest complete checkpoint holds (a checkpoint is saved after a chunk: checkpoints/<chunk>/). No jax
here, so a campaign's ``status`` reads run directories without starting it."""
from __future__ import annotations

from pathlib import Path

from .checkpoint import CHECKPOINT_DIR, newest_complete


def blocks_per_chunk(num_evals: int, chunks: int) -> int:
    """Largest divisor of num_evals not above ceil(num_evals / chunks), so every chunk has the same
    shape and the chunk program compiles once."""
    target = max(1, -(-num_evals // max(chunks, 1)))
    return max(d for d in range(1, target + 1) if num_evals % d == 0)


def checkpointed_steps(run_dir: Path, total_steps: int, eval_every: int, chunks: int) -> int:
    """Env steps per seed that the newest complete checkpoint of ``run_dir`` holds, which is what a resume
    continues from (0 without one): chunk c's checkpoint holds c + 1 chunks of ``blocks_per_chunk``
    evaluation periods."""
    chunk = newest_complete(Path(run_dir) / CHECKPOINT_DIR)
    num_evals = total_steps // eval_every
    if chunk is None or num_evals < 1:
        return 0
    return min((chunk + 1) * blocks_per_chunk(num_evals, chunks) * eval_every, num_evals * eval_every)
