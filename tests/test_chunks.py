"""The runner's chunk arithmetic and the checkpoint schedule, against brute-force loops written here."""
from __future__ import annotations

import pytest

from gedisc_jax.host.checkpoint import Checkpoints
from gedisc_jax.host.chunks import blocks_per_chunk


def test_blocks_per_chunk_is_the_largest_divisor_within_the_target():
    for num_evals in range(1, 41):
        for chunks in range(1, 12):
            got = blocks_per_chunk(num_evals, chunks)
            assert num_evals % got == 0  # every chunk the same shape
            target = -(-num_evals // chunks)  # ceil: at least `chunks` chunks
            assert got <= target
            assert all(num_evals % d for d in range(got + 1, target + 1)), (num_evals, chunks, got)
    assert blocks_per_chunk(8, 1) == 8 and blocks_per_chunk(8, 3) == 2 and blocks_per_chunk(7, 2) == 1


@pytest.mark.parametrize("every,per_chunk", [(3, 2), (5, 4), (4, 4), (2, 6), (7, 3), (0, 2)])
def test_checkpoints_due_when_every_is_not_a_multiple_of_the_chunk(tmp_path, every, per_chunk):
    """A chunk is saved iff some iteration it ran is a multiple of ``every``: walk the iterations one by
    one. Checkpoints then never lag more than one chunk behind the schedule."""
    ckpt = Checkpoints(tmp_path / f"{every}_{per_chunk}", every, per_chunk)
    for chunk in range(12):
        iterations = range(chunk * per_chunk + 1, (chunk + 1) * per_chunk + 1)
        want = every > 0 and any(i % every == 0 for i in iterations)
        assert ckpt.due(chunk) == want, (every, per_chunk, chunk)
