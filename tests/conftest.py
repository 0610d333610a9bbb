"""Shared test setup: two host devices, tiny learner configs and a persistent compilation cache."""

import os

# Two CPU devices on any machine, so that the seed-axis sharding is tested everywhere; must
# precede the first import of jax.
if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_force_host_platform_device_count=2").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from catsac_jax.transition import Transition  # noqa: E402
from catsac_jax.config import Config  # noqa: E402

jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("CATSAC_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

OBS_DIM, ACT_DIM, BATCH = 5, 3, 32


def tiny_config(**overrides) -> Config:
    """Table 2 structure with tiny sizes so that tests compile and run in seconds."""
    sizes = dict(hidden_size=16, hidden_layers=2, curiosity_hidden_size=16, curiosity_layers=2,
                 curiosity_features=8, batch_size=BATCH)
    sizes.update(overrides)
    return Config(**sizes)


def random_batch(key, batch=BATCH, obs_dim=OBS_DIM, act_dim=ACT_DIM) -> Transition:
    k = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(k[0], (batch, obs_dim)),
        action=jnp.tanh(jax.random.normal(k[1], (batch, act_dim))),
        reward=jax.random.normal(k[2], (batch,)),
        next_obs=jax.random.normal(k[3], (batch, obs_dim)),
        terminated=jax.random.bernoulli(k[4], 0.2, (batch,)),
        truncated=jnp.zeros((batch,), jnp.bool_),
    )


@pytest.fixture
def batch():
    return random_batch(jax.random.PRNGKey(42))


SWEPT_BETAS = [0.1, 0.5]


@pytest.fixture(scope="session")
def sweep_runs(tmp_path_factory):
    """A 2-point grid over beta x 2 seeds as one program (catsac, 300 steps), and each point as
    its own run: {beta: RunResult}. Shared by the sweep and plot tests."""
    from catsac_jax import train
    from tests.test_train import TINY

    tmp = tmp_path_factory.mktemp("sweep")

    def config(name, **overrides):
        return tiny_config(**{**TINY, "algo": "catsac", "seeds": 2, "total_steps": 300,
                              "checkpoint_every": 300, "run_dir": str(tmp / name), **overrides})

    swept = train.run(config("grid", sweep={"beta": SWEPT_BETAS}), progress=False)
    alone = {b: train.run(config(f"beta{b}", beta=b), progress=False) for b in SWEPT_BETAS}
    return swept, alone
