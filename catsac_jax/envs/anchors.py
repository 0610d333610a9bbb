"""The sparse-reward anchor task (docs/algorithm.md sec. 8; the paper's Sec. 5.4 on BipedalWalker):
a Brax locomotion env whose reward is replaced by +1 for each anchor the torso passes, anchors
every `interval` metres along x (at interval, 2 interval, ...), each paying once per episode;
the torso's x and height z are appended to the observation (BipedalWalker's hull (x, y) is its
position along the track and its height), so that the reward is a function of what the agent
sees.
"""

from __future__ import annotations

import jax.numpy as jnp
from brax import envs as brax_envs

PASSED = "anchors_passed"  # the info entry: anchors passed so far in the episode


def torso_xz(pipeline_state) -> jnp.ndarray:
    """The torso's (x, z): body 0 of a Brax locomotion system is its torso."""
    pos = pipeline_state.x.pos[0]
    return jnp.stack([pos[0], pos[2]])


def anchors_behind(x: jnp.ndarray, interval: float) -> jnp.ndarray:
    """How many anchors lie at or behind x (none behind the start line x = 0)."""
    return jnp.maximum(jnp.floor(x / interval), 0.0).astype(jnp.int32)


class AnchorReward(brax_envs.Wrapper):
    def __init__(self, env: brax_envs.Env, interval: float):
        super().__init__(env)
        self.interval = interval

    def _observe(self, state: brax_envs.State, passed: jnp.ndarray,
                 reward: jnp.ndarray) -> brax_envs.State:
        obs = jnp.concatenate([state.obs, torso_xz(state.pipeline_state).astype(state.obs.dtype)])
        return state.replace(obs=obs, reward=reward, info={**state.info, PASSED: passed})

    def reset(self, rng) -> brax_envs.State:
        state = self.env.reset(rng)
        # Anchors the start already passes (none at Brax's start poses) pay nothing.
        passed = anchors_behind(state.pipeline_state.x.pos[0, 0], self.interval)
        return self._observe(state, passed, jnp.zeros((), jnp.float32))

    def step(self, state: brax_envs.State, action) -> brax_envs.State:
        before = state.info[PASSED]
        inner = self.env.step(state.replace(obs=state.obs[:-2]), action)
        passed = jnp.maximum(before, anchors_behind(inner.pipeline_state.x.pos[0, 0], self.interval))
        return self._observe(inner, passed, (passed - before).astype(jnp.float32))

    @property
    def observation_size(self) -> int:  # envs.make's _SizedEnv answers without a reset
        return self.env.observation_size + 2
