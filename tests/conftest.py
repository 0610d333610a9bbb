"""Shared test setup: two host devices, cheap compilation, experiments/ importable, a
persistent compilation cache, the `slow` marker and the shared fixtures (helpers:
tests/helpers.py)."""

import os

# Two CPU devices on any machine, so that the seed-axis sharding is tested everywhere; and
# LLVM's least optimisation of the compiled code, because the suite spends most of its time
# compiling tiny programs that then run for a few hundred steps (a third less CPU time to
# compile and run the tiny CAT-SAC run; results move only in float32's last bits, the same
# for every test and every process it launches; experiments/benchmarks/bench_compile.py measures the
# other flags tried). Must precede the first import of jax.
for flag, value in (("--xla_force_host_platform_device_count", "2"),
                    ("--xla_backend_optimization_level", "0")):
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}={value}".strip()

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# One persistent compilation cache for this process and every process it launches (JAX reads
# its flags from the environment at import): a program compiled once in the suite is loaded,
# not compiled, by the next test or command line that builds it. Every program, however
# quick to compile: the unit tests run many functions op by op (chex's without_jit variants),
# each op its own small program, and a second run of tests/test_learner.py loads them in
# 40 CPU-s instead of compiling them in 64 (only programs of 0.5 s or more cached).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(REPO, ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# bfloat16 runs' precision probe caches its results beside it, not in the user's home.
os.environ.setdefault("CATSAC_JAX_PROBE_CACHE", os.path.join(REPO, ".jax_cache", "precision-probe.json"))


import jax  # noqa: E402
import pytest  # noqa: E402

from tests.helpers import SWEPT_BETAS, TINY, random_batch, tiny_config  # noqa: E402


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: trains or launches processes (make test-fast skips them)")


# `make test` runs two workers (pytest-xdist, `--dist loadfile`): each module runs whole on one
# worker, so its module-scoped runs are built once, and modules are handed out in collection
# order as workers free up. The costliest go first (CPU seconds of the suite's ~2300 in all,
# CATSAC_TEST_CPU below, 2026-12-17), so that no long module starts last while the other
# worker idles.
COSTLIEST_FIRST = ("test_reliability.py",  # 570
                   "test_render.py", "test_env_families.py",  # 205, 174
                   "test_user_paths.py", "test_gym_envs.py",  # ~110, ~90 (wall, 2026-12-22)
                   "test_loop.py", "test_multihost.py", "test_mujoco_campaign.py",  # 150-165
                   "test_anchors.py", "test_train.py", "test_learner.py",  # 120-130
                   "test_sharding.py", "test_swiss_roll.py", "test_resources.py",  # 50-90
                   "test_bench_gpu.py", "test_evaluate.py",  # ~60, ~35 (wall alone, 2026-12-23)
                   "test_envs.py", "test_sweep.py")  # 40-50


# CATSAC_TEST_CPU=<file>: append one JSON line per test with its wall and CPU seconds (this
# process and the command lines it waited for), to find what the suite spends its CPU on
# while other work shares the cores (wall times then mislead).
CPU_LOG = os.environ.get("CATSAC_TEST_CPU") and os.path.abspath(os.environ["CATSAC_TEST_CPU"])


def _cpu_seconds() -> float:
    import resource

    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not CPU_LOG:
        yield
        return
    import json
    import time

    wall, cpu = time.perf_counter(), _cpu_seconds()
    yield  # setup (module fixtures built for this test count here), call and teardown
    with open(CPU_LOG, "a") as fh:
        fh.write(json.dumps({"test": item.nodeid, "wall_s": round(time.perf_counter() - wall, 2),
                             "cpu_s": round(_cpu_seconds() - cpu, 2)}) + "\n")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(COSTLIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest as collected


@pytest.fixture
def batch():
    return random_batch(jax.random.PRNGKey(42))


@pytest.fixture(scope="session")
def sweep_runs(tmp_path_factory):
    """A 2-point grid over beta x 2 seeds as one program (catsac, 300 steps), and each point as
    its own run: {beta: RunResult}. Shared by the sweep and plot tests."""
    from catsac_jax import train

    tmp = tmp_path_factory.mktemp("sweep")

    def config(name, **overrides):
        return tiny_config(**{**TINY, "algo": "catsac", "seeds": 2, "total_steps": 300,
                              "checkpoint_every": 300, "run_dir": str(tmp / name), **overrides})

    swept = train.run(config("grid", sweep={"beta": SWEPT_BETAS}), progress=False)
    alone = {b: train.run(config(f"beta{b}", beta=b), progress=False) for b in SWEPT_BETAS}
    return swept, alone
