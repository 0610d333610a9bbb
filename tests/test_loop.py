"""The compiled loop: vmapped seeds, the random phase, update and curiosity cadences."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import envs, loop
from catsac_jax.algo import buffer, learner
from catsac_jax.algo.transition import Transition, example_transition
from catsac_jax.config import resolve
from tests.helpers import tiny_config

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


def _setup(**overrides):
    base = dict(env="fast", buffer_size=1000, episode_length=50, learning_starts=100,
                eval_every=100, curiosity_update_every=30, curiosity_batches=3, eval_episodes=2)
    base.update(overrides)
    cfg = resolve(tiny_config(**base))
    env = envs.make(cfg.env, cfg.backend)
    spec = loop.LoopSpec.from_config(cfg)
    init = jax.jit(jax.vmap(lambda k: loop.init(cfg, env, k)))
    chunk = jax.jit(functools.partial(loop.train_chunk, spec, env))
    return cfg, init, chunk


@pytest.fixture(scope="module")
def seed_runs():
    """Seeds 0..2 as one 3-seed program, and seed 1 alone; two chunks each."""
    cfg, init, chunk = _setup(algo="catsac")
    out = {}
    for first, count in ((0, 3), (1, 1)):
        keys = loop.seed_keys(first, count)
        states = [init(keys)]
        t = jnp.int32(0)
        for _ in range(2):
            state, t, _ = chunk(states[-1], t)
            states.append(state)
        out[count] = (keys, states)
    return out


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_seed_i_of_a_vmapped_run_is_the_single_run(seed_runs):
    keys3, states3 = seed_runs[3]
    keys1, states1 = seed_runs[1]
    np.testing.assert_array_equal(keys3[1], keys1[0])
    # Initial state (params, optimizer states, env state, keys): bitwise.
    chex.assert_trees_all_equal(_seed(states3[0], 1), _seed(states1[0], 0))
    # The first chunk is all random phase (t < learning_starts): the data is bitwise equal.
    chex.assert_trees_all_equal(_seed(states3[1].buffer, 1), _seed(states1[1].buffer, 0))
    # After learning begins XLA may change last bits with the batch size: float tolerance.
    chex.assert_trees_all_close(_seed(states3[2].learner.actor.params, 1),
                                _seed(states1[2].learner.actor.params, 0), rtol=1e-4, atol=1e-5)
    assert int(states3[2].learner.updates[1]) == int(states1[2].learner.updates[0]) > 0


def test_different_seeds_differ(seed_runs):
    _, states = seed_runs[3]
    kernel = states[2].learner.actor.params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.array_equal(kernel[0], kernel[1])
    assert not np.array_equal(states[1].buffer.data.action[0], states[1].buffer.data.action[1])


def test_random_phase_actions_are_uniform_and_updates_start_at_learning_starts(seed_runs):
    _, states = seed_runs[3]
    first = states[1]
    # Of the first 100 loop steps only the last ends at t_next = learning_starts: one update.
    assert int(first.learner.updates[0]) == 1
    actions = np.asarray(first.buffer.data.action[0, :100])
    # U[-1, 1]: inside the box, mean ~0, std ~1/sqrt(3) = 0.577 (300 values)
    assert actions.min() >= -1 and actions.max() <= 1
    assert abs(actions.mean()) < 0.15 and 0.45 < actions.std() < 0.7


@pytest.mark.parametrize("num_envs, updates_per_step", [(1, 1), (4, 2)])
def test_update_and_curiosity_cadence(num_envs, updates_per_step):
    cfg, init, chunk = _setup(algo="catsac", num_envs=num_envs, updates_per_step=updates_per_step)
    state, t, summary = chunk(init(loop.seed_keys(0, 1)), jnp.int32(0))
    state, t, summary = chunk(state, t)
    assert int(t) == 200
    # Loop steps whose end t_next reached learning_starts = 100, each with updates_per_step.
    t_next = np.arange(1, 200 // num_envs + 1) * num_envs
    assert int(state.learner.updates[0]) == np.sum(t_next >= 100) * updates_per_step
    # Curiosity every 30 env steps once the buffer holds a batch (32): at 60, 90, ..., 180.
    crossings = np.sum((t_next // 30 > (t_next - num_envs) // 30) & (t_next >= 32))
    assert int(state.learner.curiosity_updates[0]) == crossings
    assert np.isfinite(summary["critic_loss"]).all() and np.isfinite(summary["curiosity_loss"]).all()
    assert int(state.buffer.size[0]) == 200


@pytest.mark.parametrize("curiosity, num_envs, block", [
    ("xrnd", 1, loop.REFRESH_BLOCK), ("xrnd", 4, 32), ("icm", 4, 32)])
def test_curiosity_cache_equals_scoring_the_stored_states(curiosity, num_envs, block, monkeypatch):
    """With curiosity_cache=buffer the stored c(s), c(s') are what the current model gives,
    also where X-RND's refresh takes c(s') from the successor slot: across episode ends, the
    newest slots, a buffer that wraps in the middle of an add (150 slots, 4 envs) and
    several refresh blocks."""
    monkeypatch.setattr(loop, "REFRESH_BLOCK", block)
    cfg, init, chunk = _setup(algo="catsac", curiosity=curiosity, curiosity_cache="buffer",
                              buffer_size=150, num_envs=num_envs, episode_length=23)
    state, t, _ = chunk(init(loop.seed_keys(0, 1)), jnp.int32(0))
    state, t, summary = chunk(state, t)
    assert int(state.learner.curiosity_updates[0]) > 0 and int(state.buffer.size[0]) == 150
    seed0 = jax.tree.map(lambda x: x[0], state)
    ends = seed0.buffer.data.terminated | seed0.buffer.data.truncated
    assert 0 < int(jnp.sum(ends)) < 150  # some slots' s' is not their successor's s
    assert num_envs == 1 or int(seed0.buffer.ptr) % num_envs  # an add wrapped part-way
    c_obs, c_next = jax.jit(learner.curiosity_of)(seed0.learner, seed0.buffer.data)
    np.testing.assert_allclose(seed0.cache.c_obs, c_obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(seed0.cache.c_next, c_next, rtol=1e-5, atol=1e-6)


def test_curiosity_cache_modes_train_alike():
    runs = {}
    for mode in ("batch", "buffer"):
        cfg, init, chunk = _setup(algo="catsac", curiosity_cache=mode)
        state, t, _ = chunk(init(loop.seed_keys(0, 1)), jnp.int32(0))
        runs[mode] = chunk(state, t)
    assert runs["buffer"][0].cache is not None and runs["batch"][0].cache is None
    chex.assert_trees_all_close(runs["batch"][2], runs["buffer"][2], rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("steps", [8, 20])  # 24 of 37 slots filled; 60 added: wrapped, ptr % 3 == 2
def test_refresh_equals_scoring_every_transition(steps, monkeypatch):
    """refresh_cache on a buffer filled as 3 envs' streams fill it (s' is the next slot's s
    unless the episode ended), with many episode ends of both kinds and 4-slot blocks, so
    that the slots scored apart span several blocks."""
    monkeypatch.setattr(loop, "REFRESH_BLOCK", 4)
    n, obs_dim, capacity = 3, 5, 37
    rng = np.random.default_rng(steps)
    current = rng.normal(size=(n, obs_dim)).astype(np.float32)
    buf = buffer.init(example_transition(obs_dim, 2), capacity)
    for _ in range(steps):
        next_obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
        end = rng.integers(0, 5, n)  # 0: terminated, 1: truncated, else the episode goes on
        buf = buffer.add(buf, Transition(
            obs=jnp.asarray(current), action=jnp.zeros((n, 2)), reward=jnp.zeros((n,)),
            next_obs=jnp.asarray(next_obs), terminated=jnp.asarray(end == 0),
            truncated=jnp.asarray(end == 1)))
        resets = rng.normal(size=(n, obs_dim)).astype(np.float32)
        current = np.where((end <= 1)[:, None], resets, next_obs)
    size = int(buf.size)
    ends = int(jnp.sum((buf.data.terminated | buf.data.truncated)[:size]))
    assert ends + n > 2 * loop.REFRESH_BLOCK  # three blocks or more scored apart
    state = learner.init(resolve(tiny_config(algo="catsac")), obs_dim, 2, jax.random.PRNGKey(0))
    empty = loop.CuriosityCache(jnp.zeros((capacity,)), jnp.zeros((capacity,)))
    cache = jax.jit(functools.partial(loop.refresh_cache, num_envs=n))(state, buf, empty)
    c_obs, c_next = learner.curiosity_of(state, buf.data)
    np.testing.assert_allclose(cache.c_obs[:size], c_obs[:size], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cache.c_next[:size], c_next[:size], rtol=1e-5, atol=1e-6)
    # Taking every s' from the successor slot would be wrong here (the test can fail).
    naive = cache.c_obs[(jnp.arange(capacity) + n) % capacity]
    assert not np.allclose(naive[:size], c_next[:size], rtol=1e-5, atol=1e-6)


def test_one_update_per_step_equals_a_scan_of_one(seed_runs):
    """With updates_per_step=1 the update runs outside a scan (the profile then keeps its
    ops' metadata): the new state is bit for bit a one-step scan's; of the metrics, the
    curiosity mean and std (reductions fused otherwise) may differ in the last bits."""
    cfg, _, _ = _setup(algo="catsac")
    spec = loop.LoopSpec.from_config(cfg)
    assert spec.updates_per_step == 1
    ts = _seed(seed_runs[3][1][-1], 0)  # past learning_starts: a filled buffer, trained nets
    key = jax.random.PRNGKey(7)

    def scanned(ts, key):
        def one(state, k):
            idx = buffer.sample_indices(ts.buffer, k, (spec.batch_size,))
            return learner.update(state, buffer.gather(ts.buffer, idx))

        state, metrics = jax.lax.scan(one, ts.learner, jax.random.split(key, 1))
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    (state, metrics), (state_scan, metrics_scan) = (
        jax.jit(functools.partial(loop._updates, spec))(ts, key), jax.jit(scanned)(ts, key))
    chex.assert_trees_all_equal(state, state_scan)
    chex.assert_trees_all_close(metrics, metrics_scan, rtol=1e-6, atol=0)
    assert int(state.updates) == int(ts.learner.updates) + 1


def test_sac_beside_a_diagnostic_model_trains_bitwise_as_sac():
    """The mechanism study scores SAC's states with an X-RND model that acts on nothing:
    SAC's parameters, buffer and evaluations must stay bitwise plain SAC's (both cache modes
    of the model)."""
    runs = {}
    for name, extra in (("sac", {}), ("diag", dict(curiosity="xrnd")),
                        ("diag_batch", dict(curiosity="xrnd", curiosity_cache="batch"))):
        cfg, init, chunk = _setup(algo="sac", **extra)
        state, t = init(loop.seed_keys(0, 2)), jnp.int32(0)
        for _ in range(3):
            state, t, summary = chunk(state, t)
        runs[name] = (state, summary)
    sac_state, sac_summary = runs["sac"]
    for name in ("diag", "diag_batch"):
        state, summary = runs[name]
        assert state.learner.curiosity is not None and int(state.learner.curiosity_updates[0]) > 0
        for part in ("actor", "critic", "temperature", "key"):
            chex.assert_trees_all_equal(getattr(state.learner, part),
                                        getattr(sac_state.learner, part))
        chex.assert_trees_all_equal(state.buffer, sac_state.buffer)
        chex.assert_trees_all_equal(state.env, sac_state.env)
        np.testing.assert_array_equal(summary["critic_loss"], sac_summary["critic_loss"])
