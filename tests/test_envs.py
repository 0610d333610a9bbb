"""Termination and truncation through the loop into the buffer (Brax's `fast` env and a
pure-JAX toy env, tests/helpers.py: FallingPoint), termination from a real MJX env, and the
evaluation's episode bookkeeping on the toy env."""

import functools
import importlib.util

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import envs, loop
from catsac_jax.config import resolve
from tests.helpers import FallingPoint, tiny_config


def _random_phase_buffer(env, episode_length, num_envs, steps):
    """Run `steps` loop steps of uniform random actions on `env` (a name or an env); return
    the seed-0 buffer data."""
    name = env if isinstance(env, str) else "fast"  # the config's env is not built from here
    cfg = resolve(tiny_config(env=name, algo="sac", num_envs=num_envs, buffer_size=1000,
                              episode_length=episode_length, learning_starts=10_000,
                              eval_every=steps * num_envs))
    env = envs.make(cfg.env, cfg.backend) if isinstance(env, str) else env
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


def test_mjx_comes_without_its_warp_backend_and_warp_stays_importable():
    """(Half of the trainer's ~6 s of imports was MJX loading warp, which nothing here runs;
    an MJX run's metrics are bitwise those with warp loaded, MJX_GPU_DEFAULT_WARP=true.)"""
    import sys

    from mujoco.mjx import warp as mjx_warp

    assert "mujoco.mjx" in sys.modules and mjx_warp.WARP_INSTALLED is False
    assert "warp" not in sys.modules  # neither loaded nor left blocked (a None entry)
    assert importlib.util.find_spec("warp") is not None  # installed: a user's import works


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


def test_termination_goes_through_the_loop_into_the_buffer():
    n = 2
    data = _random_phase_buffer(FallingPoint(), 1000, n, steps=150)
    terminated = data.terminated
    assert terminated.sum() >= 3
    # FallingPoint terminates exactly when |x| leaves [-1, 1]; no truncation at 1000 steps.
    np.testing.assert_array_equal(terminated, np.abs(data.next_obs[:, 0]) > 1.0)
    assert not data.truncated.any()
    # The stored s' is the terminal state; the env's next step starts from a reset (|x| <= 0.5).
    after = np.nonzero(terminated)[0] + n
    after = after[after < len(terminated)]
    assert np.all(np.abs(data.obs[after, 0]) <= 0.5) and np.all(data.obs[after, 1] == 0.0)


def test_termination_from_inverted_pendulum():
    """A Brax env's own `done` is a termination (the loop stores what `envs.step` returns: the
    test above): one jitted program of env steps, not a whole training chunk (~2.7x the CPU)."""
    env, num_envs, steps = envs.make("inverted_pendulum", "mjx"), 3, 60
    # (and it has a MuJoCo model: the done line offers render for it, not for a pure-JAX env)
    assert envs.drawable(env) and not envs.drawable(envs.make("fast", "mjx"))
    assert not envs.drawable(FallingPoint())

    @jax.jit
    def transitions(key):
        def one(state, key):
            act_key, reset_key = jax.random.split(key)
            action = jax.random.uniform(act_key, (num_envs, env.action_size), minval=-1, maxval=1)
            state, transition, _, _ = envs.step(env, state, action,
                                                jax.random.split(reset_key, num_envs), 1000)
            return state, transition
        start_key, key = jax.random.split(key)
        return jax.lax.scan(one, envs.reset(env, start_key, num_envs), jax.random.split(key, steps))[1]

    data = jax.tree.map(lambda x: np.asarray(x).reshape(steps * num_envs, *x.shape[2:]),
                        transitions(jax.random.PRNGKey(0)))
    assert data.terminated.sum() >= 2
    # The pendulum terminates exactly when the pole angle leaves [-0.2, 0.2].
    np.testing.assert_array_equal(data.terminated, np.abs(data.next_obs[:, 1]) > 0.2)
    assert not (data.terminated & data.truncated).any()


def test_evaluate_stops_counting_at_termination_and_stepping_after_the_last():
    env = FallingPoint()

    def policy(obs):  # [1 policy, 3 episodes, obs_dim]
        return jnp.ones(obs.shape[:2] + (1,))

    returns, steps = jax.jit(lambda k: envs.evaluate(env, policy, k[None], 3, 200))(
        jax.random.PRNGKey(0))
    # Reward is 1 per step alive: each return is the step at which that episode terminated.
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3))
    step = jax.jit(jax.vmap(env.step))
    alive, total, taken = np.ones(3, bool), np.zeros(3), 0
    for _ in range(200):
        state = step(state, jnp.ones((3, 1)))
        taken += 1
        total += np.where(alive, np.asarray(state.reward), 0.0)
        alive &= np.asarray(state.done) < 0.5
        if not alive.any():
            break
    chex.assert_shape(returns, (1, 3))
    assert len(set(np.asarray(returns[0]))) > 1  # the episodes end at different steps
    np.testing.assert_allclose(returns[0], total)
    assert np.all(returns < 200)
    assert int(steps) == taken == int(returns.max())  # no step after the last termination


def _full_length_returns(env, policy, key, episodes, episode_length):
    """One policy's evaluation as a fixed-length scan that steps every episode
    `episode_length` times (how it was computed before the early end): the reference."""
    start = envs.reset(env, key, episodes).brax

    def one_step(carry, _):
        state, total, alive = carry
        nxt = envs._strong(jax.vmap(env.step)(state, policy(state.obs.astype(jnp.float32))))
        total = total + jnp.where(alive, nxt.reward, 0.0)
        return (nxt, total, alive & (nxt.done < 0.5)), None

    init = (start, jnp.zeros((episodes,), jnp.float32), jnp.ones((episodes,), jnp.bool_))
    return jax.lax.scan(one_step, init, None, length=episode_length)[0][1]


def test_evaluation_of_several_policies_equals_each_full_length_rollout():
    env = FallingPoint()
    weights = jax.random.normal(jax.random.PRNGKey(3), (2, env.observation_size, env.action_size))

    def policy(w, obs):  # depends on the state, so that every episode ends at its own step
        return jnp.tanh(obs @ w)

    keys = jax.random.split(jax.random.PRNGKey(1), 2)  # two policies, as two seeds are
    returns, steps = jax.jit(lambda k: envs.evaluate(
        env, lambda obs: jax.vmap(policy)(weights, obs), k, 4, 300))(keys)
    reference = jax.jit(jax.vmap(lambda w, k: _full_length_returns(
        env, lambda obs: policy(w, obs), k, 4, 300)))(weights, keys)
    chex.assert_shape(returns, (2, 4))
    # The same returns (XLA compiles the two loops apart, so float32 may round differently).
    np.testing.assert_allclose(returns, reference, rtol=1e-5)
    assert len(np.unique(np.asarray(returns).round())) > 2  # the episodes ended at different steps
    # One loop for all: it ends with the last episode of either policy, and no later.
    assert int(steps) == int(np.asarray(reference).max()) < 300


def test_a_non_finite_action_steps_the_env_as_a_zero_action():
    """A run trained on past its divergence acts NaN: its envs step as with action 0 (they
    stay finite, so a terminating env does not end every episode at every step), and every
    finite action is stepped exactly as given, in training and in evaluation."""
    env, n = FallingPoint(), 4
    state = envs.reset(env, jax.random.PRNGKey(0), n)
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    given = jnp.array([[jnp.nan], [0.3], [jnp.inf], [-jnp.inf]])
    stepped = jax.jit(lambda a: envs.step(env, state, a, keys, 50))
    chex.assert_trees_all_equal(stepped(given), stepped(jnp.array([[0.0], [0.3], [0.0], [0.0]])))
    assert np.isfinite(np.asarray(stepped(given)[1].next_obs)).all()
    assert float(envs.finite_action(jnp.float32(-0.7))) == np.float32(-0.7)

    def evaluated(value):
        returns, _ = envs.evaluate(env, lambda obs: jnp.full(obs.shape[:-1] + (1,), value),
                                   jax.random.split(jax.random.PRNGKey(2), 2), 3, 40)
        return np.asarray(returns)

    np.testing.assert_array_equal(evaluated(jnp.nan), evaluated(0.0))
