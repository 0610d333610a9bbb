"""The memory estimate: one run's footprint from shapes, times the run count, bounding what the
compiled programs really allocate; the refusal names the key to lower."""

import dataclasses
import os
import subprocess
import sys

import pytest

from catsac_jax import envs
from catsac_jax.config import Config, ConfigError, grid_points, runs
from catsac_jax.host import programs, resources
from catsac_jax.rundir import lifecycle
from tests.helpers import REPO, TINY, cli_env, tiny_config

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
    with pytest.raises(ConfigError) as err:  # a resume cannot change buffer_size
        resources.check_fits(_estimate(available=6 * 2**30, runs=4), "seeds=4", resuming=True)
    assert str(err.value).endswith("times seeds=4: a resume keeps the run's sizes: free memory "
                                   "(other processes), or set memory_check=false to try anyway")
    resources.check_fits(_estimate(available=None, runs=10**6), "seeds=1000000")  # unknown: runs


def test_a_huge_grid_is_counted_not_built():
    values = [float(v) for v in range(1, 1001)]
    cfg = Config(seeds=3, sweep={"lr": values, "tau": [v / 2000 for v in values],
                                 "gamma": [v / 2000 for v in values]})
    assert grid_points(cfg) == 10**9 and runs(cfg) == 3 * 10**9  # instantly: no list of 1e9
    assert grid_points(dataclasses.replace(cfg, sweep={})) == 1


def _fake_cgroups(tmp_path, version: int, limits: dict[str, str], usage: int = 2**30):
    """A cgroup hierarchy under tmp_path with the process in /job/step: `limits` maps each
    cgroup path ("/", "/job", "/job/step") to its limit file's text; /proc files to match."""
    mount = tmp_path / ("unified" if version == 2 else "memory")
    limit_name, usage_name = (("memory.max", "memory.current") if version == 2 else
                              ("memory.limit_in_bytes", "memory.usage_in_bytes"))
    for path, text in limits.items():
        d = mount / path.strip("/")
        d.mkdir(parents=True, exist_ok=True)
        (d / limit_name).write_text(text + "\n")
        (d / usage_name).write_text(f"{usage}\n")
    (tmp_path / "cgroup").write_text("0::/job/step\n" if version == 2 else
                                     "5:devices:/\n4:memory:/job/step\n1:cpu:/\n")
    fstype = "cgroup2 cgroup2 rw" if version == 2 else "cgroup cgroup rw,memory"
    (tmp_path / "mountinfo").write_text(
        f"32 23 0:29 / /proc rw - proc proc rw\n36 32 0:33 / {mount} rw,relatime - {fstype}\n")
    (tmp_path / "meminfo").write_text("MemTotal: 24000000 kB\nMemAvailable: 23000000 kB\n")
    return str(tmp_path / "cgroup"), str(tmp_path / "mountinfo"), str(tmp_path / "meminfo")


@pytest.mark.parametrize("version", [1, 2])
def test_the_memory_check_reads_the_limits_of_the_processs_own_cgroups(tmp_path, version):
    """A SLURM job's or a container's limit is on the process's cgroup (or one above it), not
    on the hierarchy's root; the smallest headroom wins, and the refusal names its file."""
    unlimited = "max" if version == 2 else str(2**63 - 4096)
    proc_cgroup, mountinfo, meminfo = _fake_cgroups(
        tmp_path, version, {"/": unlimited, "/job": str(3 * 2**30), "/job/step": str(8 * 2**30)})
    limits = resources.cgroup_limits(proc_cgroup, mountinfo)
    assert sorted(x.limit for x in limits) == [3 * 2**30, 8 * 2**30]  # the root is unlimited
    available, source = resources._host_available(meminfo, proc_cgroup, mountinfo)
    # 3 GiB limit - 1 GiB used, plus what the process holds (counted in the usage too, so
    # never above the limit: a test worker may hold over 1 GiB)
    assert 2 * 2**30 < available <= 3 * 2**30
    assert "job" in source and "/job/step" not in source
    assert source.startswith("the memory limit of 3.0 GiB in ") and source.endswith(
        "memory.max" if version == 2 else "memory.limit_in_bytes")
    est = dataclasses.replace(_estimate(available=available), available_from=source)
    with pytest.raises(ConfigError) as err:
        resources.check_fits(est, "seeds=1")
    assert f"available: {available / 2**30:.1f} GiB ({source})" in str(err.value)
    # no limit anywhere: MemAvailable alone, said as before
    proc_cgroup, mountinfo, meminfo = _fake_cgroups(tmp_path / "free", version, {"/": unlimited})
    available, source = resources._host_available(meminfo, proc_cgroup, mountinfo)
    assert source == "" and available >= 23000000 * 1024


def _memory_cgroup_dir():
    """A fresh child of this process's memory cgroup (v1 or v2) where one can be made (root,
    a writable hierarchy with the memory controller), else None."""
    for fstype, point, root, options in resources._mounts("/proc/self/mountinfo"):
        if fstype == "cgroup" and "memory" not in options:
            continue
        with open("/proc/self/cgroup") as fh:
            entries = [line.strip().split(":", 2) for line in fh]
        mine = [p for h, c, p in entries if (fstype == "cgroup2" and h == "0") or
                (fstype == "cgroup" and "memory" in c.split(","))]
        if not mine:
            continue
        parent = os.path.join(point, os.path.relpath(mine[0], root))
        limit = "memory.max" if fstype == "cgroup2" else "memory.limit_in_bytes"
        child = os.path.join(parent, f"catsac_test_{os.getpid()}")
        try:
            os.mkdir(child)
        except OSError:
            continue
        if os.path.exists(os.path.join(child, limit)):
            return child, limit
        os.rmdir(child)
    return None


@pytest.mark.slow
def test_a_run_over_its_cgroups_limit_is_refused_before_it_compiles(tmp_path):
    """In a real memory cgroup of 3 GiB (what `srun --mem=3G` or `docker --memory 3g` make),
    ant with 16 seeds of a 1M buffer was accepted and then killed by the kernel (exit 137,
    nothing said): now it is one line naming the limit, exit 2, nothing written."""
    made = _memory_cgroup_dir()
    if made is None:
        pytest.skip("no memory cgroup can be made here (needs root and a writable cgroup "
                    "hierarchy with the memory controller)")
    child, limit_name = made
    try:
        with open(os.path.join(child, limit_name), "w") as fh:
            fh.write(str(3 * 2**30))
        procs = os.path.join(child, "cgroup.procs")

        def enter():
            with open(procs, "w") as fh:
                fh.write(str(os.getpid()))

        proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", "env=ant", "seeds=16",
                               "buffer_size=1000000", f"run_dir={tmp_path / 'run'}"],
                              cwd=REPO, env=cli_env(), capture_output=True, text=True,
                              timeout=300, preexec_fn=enter)
    finally:
        os.rmdir(child)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: the run does not fit: "), lines
    assert f"(the memory limit of 3.0 GiB in {os.path.join(child, limit_name)})" in lines[0]
    assert not (tmp_path / "run").exists()
