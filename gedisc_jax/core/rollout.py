"""Acting: collect one batch of E envs × T steps with the current policy (``lax.scan``)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gedisc_jax.envs.base import Env, EnvState

from .networks import Networks
from .normalization import Normalizer, normalize_obs


class Transition(struct.PyTreeNode):
    """One stored sample; in a batch every leaf is [T, E, ...]. Observations and rewards are raw."""

    obs: jax.Array
    next_obs: jax.Array  # true s_{t+1}, the final observation at episode ends
    action: jax.Array  # unclipped sample (the env clips); log-probs refer to this
    reward: jax.Array
    termination: jax.Array
    truncation: jax.Array
    behaviour_log_prob: jax.Array  # joint log mu(a|s) at collection time
    behaviour_log_prob_per_dim: jax.Array  # [.., D], for DISC's per-dimension ratios
    behaviour_params: object  # the behaviour distribution's parameters: (mean, log_std) or logits
    # [T, E] bool: False where the step was no transition (an engine's reset step, StepResult.valid); every
    # stage masks those rows out. None: every row is a transition (all adapters but atari_engine=ffi)
    valid: jax.Array | None = None


class RolloutStats(struct.PyTreeNode):
    finished_return_sum: jax.Array
    finished_episodes: jax.Array
    finished_return: jax.Array  # [T, E] raw return of the episode that ended at each step (0 where none)
    finished: jax.Array  # [T, E] bool


LAST_EPISODES = 100  # Table I's "average over the last 100 training episodes"


class EpisodeLog(struct.PyTreeNode):
    """Raw returns of finished training episodes (Table I): running sum and count over the whole run,
    and the last ``LAST_EPISODES`` in a ring."""

    return_sum: jax.Array
    count: jax.Array  # int32, episodes finished so far
    last: jax.Array  # [LAST_EPISODES] ring, written at count % LAST_EPISODES

    @classmethod
    def create(cls) -> "EpisodeLog":
        return cls(jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32), jnp.zeros((LAST_EPISODES,), jnp.float32))

    def record(self, stats: RolloutStats) -> "EpisodeLog":
        """Append the episodes of one rollout in time order (envs in index order within a step)."""
        returns = stats.finished_return.reshape(-1)
        finished = stats.finished.reshape(-1)
        n = finished.sum()
        rank = jnp.cumsum(finished) - 1  # 0-based order among this rollout's episodes
        # only the newest LAST_EPISODES can survive, so ring positions never collide
        keep = finished & (rank >= n - LAST_EPISODES)
        pos = jnp.where(keep, (self.count + rank) % LAST_EPISODES, LAST_EPISODES)
        return EpisodeLog(self.return_sum + jnp.sum(jnp.where(finished, returns, 0.0)), self.count + n,
                          self.last.at[pos].set(returns, mode="drop"))

    def summary(self) -> dict:
        """(mean over all finished episodes, mean over the last min(count, 100)); NaN before any."""
        n_last = jnp.minimum(self.count, LAST_EPISODES)
        valid = jnp.arange(LAST_EPISODES) < n_last
        return {"train_return_all": self.return_sum / self.count,
                "train_return_last100": jnp.sum(jnp.where(valid, self.last, 0.0)) / n_last}


def collect_rollout(env: Env, networks: Networks, params, env_state: EnvState, normalizer: Normalizer,
                    key: jax.Array, num_steps: int, gamma, refresh_pool: bool = True):
    """Run T steps; returns (env_state, normalizer, batch [T, E, ...], stats).

    The normaliser is updated at every step (as VecNormalize does), so the policy sees each
    observation normalised with the statistics of that moment. ``refresh_pool=False`` keeps the
    reset pool as it is (right after ``env.reset``, which made a fresh one).
    """
    key, pool_key = jax.random.split(key)
    if refresh_pool:
        env_state = env.refresh_reset_pool(env_state, pool_key)

    def step(carry, step_key):
        env_state, normalizer = carry
        raw_obs = env_state.obs
        dist_params = networks.policy(params, normalize_obs(normalizer.obs_rms, raw_obs))
        action = networks.sample(dist_params, step_key)
        joint, per_dim = networks.log_prob(dist_params, action)
        env_state, res = env.step(env_state, action)
        normalizer = normalizer.observe(res.obs, res.reward, res.termination | res.truncation, gamma, res.valid)
        transition = Transition(raw_obs, res.final_obs, action, res.reward, res.termination, res.truncation,
                                joint, per_dim, dist_params, res.valid)
        ended = res.termination | res.truncation if res.episode_end is None else res.episode_end
        return (env_state, normalizer), (transition, res.finished_return, ended)

    (env_state, normalizer), (batch, finished_return, finished) = jax.lax.scan(
        step, (env_state, normalizer), jax.random.split(key, num_steps))
    stats = RolloutStats(finished_return.sum(), finished.sum(), finished_return, finished)
    return env_state, normalizer, batch, stats
