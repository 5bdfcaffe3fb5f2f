"""The ring buffer of the last M batches (core/buffer.py): wrap-around, slot validity, time order."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from gedisc_jax.core.buffer import add_batch, init_buffer, slot_order, time_ordered
from gedisc_jax.core.rollout import Transition
from helpers import f32


T_BUF, E_BUF, M_BUF = 3, 2, 4


def _fake_batch(b):
    """Every leaf tagged with 1000·(b+1) + 10·t + e (+ a leaf-specific offset)."""
    t = np.arange(T_BUF)[:, None]
    e = np.arange(E_BUF)[None, :]
    tag = f32(1000 * (b + 1) + 10 * t + e)  # [T, E]
    return Transition(
        obs=jnp.asarray(np.stack([tag, tag + 0.5], -1)),
        next_obs=jnp.asarray(np.stack([tag + 1, tag + 1.5], -1)),
        action=jnp.asarray(tag[..., None] + 0.25),
        reward=jnp.asarray(tag + 0.125),
        termination=jnp.asarray((tag.astype(np.int64) + b) % 2 == 0),
        truncation=jnp.asarray(np.full((T_BUF, E_BUF), b % 2 == 1)),
        behaviour_log_prob=jnp.asarray(-tag),
        behaviour_log_prob_per_dim=jnp.asarray(-tag[..., None]),
        behaviour_params=jnp.asarray(tag[..., None] * 2),  # e.g. logits; any pytree is stored
        valid=jnp.asarray((tag.astype(np.int64) // 10 + b) % 3 != 0),  # masked rows (atari_engine=ffi) move too
    )


def test_replay_buffer_wraparound_and_time_order():
    batches = [_fake_batch(b) for b in range(6)]
    buf = init_buffer(batches[0], M_BUF)
    assert buf.num_slots == M_BUF
    assert not np.asarray(buf.slot_valid).any()
    assert int(buf.write_ptr) == 0
    for leaf, ex in zip(jax.tree_util.tree_leaves(buf.data), jax.tree_util.tree_leaves(batches[0])):
        assert leaf.shape == (M_BUF,) + ex.shape and leaf.dtype == ex.dtype
        assert not np.asarray(leaf).any()  # zero-initialised
    add = jax.jit(add_batch)
    view = jax.jit(time_ordered)
    order_fn = jax.jit(slot_order)
    zero = jax.tree_util.tree_map(lambda x: np.zeros_like(np.asarray(x)), batches[0])
    for k in range(1, 7):  # k batches added so far
        buf = add(buf, batches[k - 1])
        # reference written without modular arithmetic on the pointer: batch j lives in slot j mod M
        slot_of = {}
        for j in range(k):
            slot_of[j % M_BUF] = j  # later batches overwrite
        kept = sorted(slot_of.values())  # batch ids present, oldest → newest
        unwritten = [s for s in range(M_BUF) if s not in slot_of]
        assert int(buf.write_ptr) == k % M_BUF
        valid_ref = np.array([s in slot_of for s in range(M_BUF)])
        np.testing.assert_array_equal(np.asarray(buf.slot_valid), valid_ref)

        order = np.asarray(order_fn(buf))
        assert sorted(order.tolist()) == list(range(M_BUF))
        n_invalid = len(unwritten)
        # never-written slots first, then the written ones oldest → newest
        assert sorted(order[:n_invalid].tolist()) == unwritten
        assert order[n_invalid:].tolist() == [j % M_BUF for j in kept]

        data, valid = view(buf)
        np.testing.assert_array_equal(np.asarray(valid), [False] * n_invalid + [True] * len(kept))
        expected_slots = [zero] * n_invalid + [jax.tree_util.tree_map(np.asarray, batches[j]) for j in kept]
        for name in Transition.__dataclass_fields__:
            got = np.asarray(getattr(data, name))
            want = np.concatenate([np.asarray(getattr(s, name)) for s in expected_slots], axis=0)
            assert got.shape == (M_BUF * T_BUF,) + np.asarray(getattr(batches[0], name)).shape[1:]
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want, err_msg=f"{name} after {k} batches")
        # the newest batch is the last T rows
        np.testing.assert_array_equal(np.asarray(data.obs)[-T_BUF:], np.asarray(batches[k - 1].obs))
        # the oldest row of a full buffer is batch k−M
        if k >= M_BUF:
            np.testing.assert_array_equal(np.asarray(data.reward)[:T_BUF], np.asarray(batches[k - M_BUF].reward))
    # after 6 batches: slots hold [4, 5, 2, 3], ptr 2, time order 2, 3, 4, 5
    np.testing.assert_array_equal(np.asarray(buf.data.reward)[:, 0, 0],
                                  [5000.125, 6000.125, 3000.125, 4000.125])
