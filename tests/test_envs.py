"""Termination and truncation from real Brax environments, through the loop into the buffer."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import envs, loop
from catsac_jax.config import resolve
from tests.helpers import tiny_config


def _random_phase_buffer(env_name, episode_length, num_envs, steps):
    """Run `steps` loop steps of uniform random actions; return the seed-0 buffer data."""
    cfg = resolve(tiny_config(env=env_name, algo="sac", num_envs=num_envs, buffer_size=1000,
                              episode_length=episode_length, learning_starts=10_000,
                              eval_every=steps * num_envs))
    env = envs.make(cfg.env, cfg.backend)
    spec = loop.LoopSpec.from_config(cfg)
    state = jax.jit(jax.vmap(lambda k: loop.init(cfg, env, k)))(loop.seed_keys(0, 1))
    state, t, _ = jax.jit(functools.partial(loop.train_chunk, spec, env))(state, jnp.int32(0))
    assert int(t) == steps * num_envs
    data = jax.tree.map(lambda x: np.asarray(x[0]), state.buffer.data)
    return jax.tree.map(lambda x: x[: steps * num_envs], data)


def test_unknown_env_and_backend_are_refused():
    with pytest.raises(ValueError, match="not a Brax environment"):
        envs.make("antt", "mjx")
    with pytest.raises(ValueError, match="backend"):
        envs.make("ant", "bullet")
    assert {"ant", "hopper", "inverted_pendulum", "fast"} <= set(envs.names())


def test_truncation_keeps_the_true_next_obs_and_bootstraps():
    n, length = 2, 5
    data = _random_phase_buffer("fast", length, n, steps=12)
    step_of = np.arange(12 * n) // n  # slot -> loop step (envs interleaved)
    truncated = data.truncated
    np.testing.assert_array_equal(truncated, (step_of % length) == length - 1)
    assert not data.terminated.any()  # `fast` never terminates
    # The stored s' of a truncated step is the last real state, not the reset observation...
    assert np.all(np.abs(data.next_obs[truncated]).sum(-1) > 0)
    # ... and the step after it starts from the reset state (zeros for `fast`).
    after = np.nonzero(truncated)[0] + n
    after = after[after < len(truncated)]
    np.testing.assert_array_equal(data.obs[after], 0.0)
    # Within an episode, s' of one step is s of the next.
    cont = np.nonzero(~truncated)[0]
    cont = cont[cont + n < len(truncated)]
    np.testing.assert_array_equal(data.next_obs[cont], data.obs[cont + n])


def test_termination_from_inverted_pendulum():
    data = _random_phase_buffer("inverted_pendulum", 1000, 2, steps=60)
    assert data.terminated.sum() >= 2
    # The pendulum terminates exactly when the pole angle leaves [-0.2, 0.2].
    np.testing.assert_array_equal(data.terminated, np.abs(data.next_obs[:, 1]) > 0.2)
    assert not (data.terminated & data.truncated).any()


def test_evaluate_stops_counting_at_termination():
    env = envs.make("inverted_pendulum", "mjx")
    def policy(obs):
        return jnp.ones((obs.shape[0], 1))

    returns = jax.jit(lambda k: envs.evaluate(env, policy, k, 3, 200))(jax.random.PRNGKey(0))
    # Reward is 1 per step alive: each return is the step at which that episode terminated.
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3))
    step = jax.jit(jax.vmap(env.step))
    alive, total = np.ones(3, bool), np.zeros(3)
    for _ in range(200):
        state = step(state, jnp.ones((3, 1)))
        total += np.where(alive, np.asarray(state.reward), 0.0)
        alive &= np.asarray(state.done) < 0.5
        if not alive.any():
            break
    np.testing.assert_allclose(returns, total)
    assert np.all(returns < 200)
