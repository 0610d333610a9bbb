"""The memory estimate: one run's footprint from shapes, times the run count, bounding what the
compiled programs really allocate; the refusal names the key to lower."""

import dataclasses

import pytest

from catsac_jax import envs
from catsac_jax.config import Config, ConfigError, grid_points, runs
from catsac_jax.host import programs, resources
from catsac_jax.rundir import lifecycle
from tests.helpers import TINY, tiny_config

GIB = resources.GIB


def _config(**overrides):
    return lifecycle.check_config(tiny_config(**{**TINY, "algo": "catsac", "total_steps": 200,
                                             "seeds": 2, **overrides}))


@pytest.fixture(scope="module")
def fast_env():
    return envs.make("fast", "mjx")


def test_footprint_is_one_runs_state_and_scales_with_the_run_count(fast_env):
    cfg = _config(sweep={"lr": [1e-3, 3e-4, 1e-4]})
    progs = programs.build(cfg, fast_env)
    whole = programs.abstract_state(progs, programs.run_inputs(cfg, progs))
    per_run = programs.footprint(cfg, fast_env)
    assert per_run.state * runs(cfg) == resources.nbytes(whole)  # exact, 6 runs
    assert per_run.buffer * runs(cfg) == resources.nbytes(whole.buffer) + resources.nbytes(whole.cache)
    assert per_run.total == per_run.state + per_run.working == sum(per_run.parts.values())
    est = resources.estimate(per_run, runs(cfg), 1)
    assert est.needed_bytes == per_run.total * 6 + resources.HOST_OVERHEAD_BYTES


@pytest.mark.parametrize("overrides", [dict(algo="sac"), dict(hidden_size=256, hidden_layers=3)])
def test_the_estimate_from_sizes_is_a_lower_bound_of_the_traced_one(fast_env, overrides):
    cfg = _config(**overrides)
    traced = programs.footprint(cfg, fast_env)
    sized = resources.from_sizes(cfg, programs.transition_bytes(fast_env),
                                 fast_env.observation_size, fast_env.action_size)
    assert sized.partial and not traced.partial
    assert sized.buffer == cfg.buffer_size * programs.transition_bytes(fast_env) <= traced.buffer
    assert sized.parts["buffer_size"] <= traced.parts["buffer_size"]
    # the weights are most of the learner's state (biases, log alpha, optimiser counts aside)
    learner = traced.parts["hidden_size"] / (1 + resources.GRADIENT_FRACTION)
    assert 0.8 * learner <= sized.parts["hidden_size"] <= learner
    assert sized.total <= traced.total


@pytest.mark.slow
@pytest.mark.parametrize("sizes", [
    # the update's activations (and a run that gets past its random phase)
    dict(batch_size=2048, buffer_size=4096, learning_starts=2048, total_steps=2100),
    dict(hidden_size=512),  # gradients and Adam updates
    dict(eval_episodes=1000),  # the evaluation's envs
], ids=["batch", "hidden", "eval_episodes"])
def test_working_set_bounds_what_xla_allocates(fast_env, sizes):
    """XLA's own accounting of the compiled chunk and evaluation (temporaries) stays below the
    estimated working set, and within a factor 8 of it (the estimate does not refuse runs
    that would fit)."""
    cfg = _config(**sizes)
    progs = programs.build(cfg, fast_env)
    chunk, evaluate = programs.compile_all(progs, programs.abstract_state(
        progs, programs.run_inputs(cfg, progs)))
    per_run = programs.footprint(cfg, fast_env)
    temp = max(chunk.memory_analysis().temp_size_in_bytes,
               evaluate.memory_analysis().temp_size_in_bytes)
    working = per_run.working * runs(cfg)
    assert temp <= working <= 8 * temp, (temp, working, per_run.parts)
    assert per_run.largest() == {"batch_size": "batch_size", "hidden_size": "hidden_size",
                                 "eval_episodes": "eval_episodes"}[next(iter(sizes))]


def _estimate(available, runs=1):
    per_run = resources.Footprint(state=3 * 2**30, buffer=2 * 2**30,
                                  parts={"buffer_size": 2 * 2**30, "hidden_size": 2**30 + 2**29,
                                         "batch_size": 2**29, "num_envs": 0, "eval_episodes": 0})
    needed = per_run.total * runs + resources.HOST_OVERHEAD_BYTES
    return resources.Estimate(per_run, runs, 1, "cpu", needed, available)


def test_refusal_names_the_largest_part_and_the_run_count():
    resources.check_fits(_estimate(available=6 * 2**30), "seeds=1")  # 5.5 GiB fits
    with pytest.raises(ConfigError) as err:
        resources.check_fits(_estimate(available=6 * 2**30, runs=4), "seeds=4")
    message = str(err.value)
    assert message.startswith("the run does not fit: it needs ~17.5 GiB of host RAM (training "
                              "state 12.00 GiB, of which replay buffers 8.00 GiB; working set "
                              "4.00 GiB; plus runtime and compilation); available: 6.0 GiB")
    assert "buffer_size sets 50% of each run's 4 GiB, times seeds=4: lower it" in message
    resources.check_fits(_estimate(available=None, runs=10**6), "seeds=1000000")  # unknown: runs


def test_a_huge_grid_is_counted_not_built():
    values = [float(v) for v in range(1, 1001)]
    cfg = Config(seeds=3, sweep={"lr": values, "tau": [v / 2000 for v in values],
                                 "gamma": [v / 2000 for v in values]})
    assert grid_points(cfg) == 10**9 and runs(cfg) == 3 * 10**9  # instantly: no list of 1e9
    assert grid_points(dataclasses.replace(cfg, sweep={})) == 1
