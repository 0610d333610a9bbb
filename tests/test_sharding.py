"""The seed axis split over two (fake CPU) devices: same results, each device its own seeds."""

import dataclasses

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from catsac_jax import rundir, train
from catsac_jax.config import ConfigError
from catsac_jax.host import metrics_log
from catsac_jax.loop import sharding
from catsac_jax.rundir import checkpoints
from tests.helpers import TINY, tiny_config

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


def _config(tmp_path, name, **overrides):
    return tiny_config(**{**TINY, "algo": "catsac", "seeds": 4, "checkpoint_every": 100,
                          "run_dir": str(tmp_path / name), **overrides})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """4 seeds for 300 steps on one device; on two devices for 200, resumed on one to 300."""
    assert jax.device_count() == 2, "conftest asks XLA for two host devices"
    tmp = tmp_path_factory.mktemp("sharding")
    one = train.run(_config(tmp, "one", devices=1, total_steps=300), progress=False)
    two = train.run(_config(tmp, "two", devices=2, total_steps=200), progress=False)
    resumed = train.run(dataclasses.replace(_config(tmp, "two", devices=1, total_steps=300),
                                            resume=str(tmp / "two")),
                        given={"resume", "devices", "total_steps"}, progress=False)
    return one, two, resumed


@pytest.fixture(scope="module")
def padded(tmp_path_factory):
    """3 seeds over two devices (the run axis padded with a copy of seed 2) for 200 steps,
    resumed the same way to 300: the checkpoint holds the 3 real runs, the resume pads again."""
    tmp = tmp_path_factory.mktemp("padded")
    first = train.run(_config(tmp, "three", seeds=3, total_steps=200), progress=False)
    resumed = train.run(dataclasses.replace(_config(tmp, "three", seeds=3, total_steps=300),
                                            resume=str(tmp / "three")),
                        given={"resume", "total_steps"}, progress=False)
    return first, resumed


def _values(rows):
    return np.array([[float(v) if v != "" else np.nan for k, v in r.items()
                      if k not in metrics_log.TIMING_COLUMNS] for r in rows])


def test_each_device_holds_only_its_seeds(runs):
    _, two, _ = runs
    for leaf in jax.tree.leaves(two.state):
        assert leaf.sharding.spec == P(sharding.SEED_AXIS)
    shards = two.state.buffer.data.obs.addressable_shards
    assert len({s.device for s in shards}) == 2
    assert [s.data.shape[0] for s in shards] == [2, 2]
    assert [s.index[0] for s in shards] == [slice(0, 2), slice(2, 4)]


def test_two_devices_and_a_resume_on_one_equal_the_one_device_run(runs):
    one, _, resumed = runs
    assert [(r["step"], r["seed"]) for r in resumed.rows] == [(r["step"], r["seed"]) for r in one.rows]
    a, b = _values(one.rows), _values(resumed.rows)
    # Bitwise where XLA allows: per-device programs see 2 seeds instead of 4, which may
    # change the vectorisation of a reduction in the last bits.
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6, equal_nan=True)
    for x, y in zip(jax.tree.leaves(jax.device_get(resumed.state.learner.actor)),
                    jax.tree.leaves(jax.device_get(one.state.learner.actor)), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("devices, seeds, message", [
    (2, 1, "devices=2 is more than seeds=1: a device would train only padding"),
    (3, 3, "devices=3 but only 2 cpu device(s) are available"),
])
def test_bad_device_counts_are_refused(devices, seeds, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sharding.device_count(devices, seeds)


def test_auto_takes_one_device_per_run_up_to_all_and_pads_the_rest():
    assert [sharding.device_count(0, s) for s in (1, 2, 3, 4, 5, 6)] == [1, 2, 2, 2, 2, 2]
    assert [sharding.padded_runs(s, 2) for s in (1, 2, 3, 4, 5, 6)] == [2, 2, 4, 4, 6, 6]
    assert [sharding.padded_runs(s, 1) for s in (1, 3, 5)] == [1, 3, 5]
    # the padded runs, plus the real runs a checkpoint gathers when there are copies
    assert [sharding.memory_runs(s, 2) for s in (2, 3, 4, 5)] == [2, 7, 4, 11]


def test_padded_runs_equal_the_same_seeds_of_an_unpadded_run(runs, padded):
    one, _, _ = runs  # seeds 0-3 on one device
    first, resumed = padded
    assert first.devices == resumed.devices == 2
    same_seeds = [r for r in one.rows if int(r["seed"]) < 3]
    assert [(r["step"], r["seed"]) for r in resumed.rows] == [(r["step"], r["seed"]) for r in same_seeds]
    np.testing.assert_allclose(_values(resumed.rows), _values(same_seeds), rtol=1e-4, atol=1e-6,
                               equal_nan=True)
    for x, y in zip(jax.tree.leaves(jax.device_get(resumed.state.learner.actor)),
                    jax.tree.leaves(jax.device_get(one.state.learner.actor)), strict=True):
        np.testing.assert_allclose(x, y[:3], rtol=1e-3, atol=1e-5)


def test_padding_never_reaches_results_or_checkpoints(padded):
    first, resumed = padded
    for result in (first, resumed):
        assert {leaf.shape[0] for leaf in jax.tree.leaves(result.state)} == {3}
        assert len({r["seed"] for r in result.rows}) == 3
    step_dir = f"{resumed.run_dir}/{rundir.CHECKPOINT_DIR}/{rundir.latest_checkpoint(resumed.run_dir)}"
    assert {shape[0] for shape, _ in checkpoints.stored_arrays(step_dir).values()} == {3}
