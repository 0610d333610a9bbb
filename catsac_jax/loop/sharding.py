"""The seed axis split over devices: every seed's state (buffer included) lives on one device,
and each device runs the training program on its own seeds with no communication.

`shard_map` rather than automatic partitioning: the per-step branches (`any(done)` resets,
the learning and curiosity cadences) then stay local to a device instead of turning into a
cross-device reduction on every env step. On a CPU, `one_cpu_device_per_core` gives XLA one
host device per core (asked for by `train.main`, `train.run` and the experiments).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from catsac_jax.config import ConfigError

SEED_AXIS = "seed"
PER_SEED = P(SEED_AXIS)  # leading axis of every state leaf and summary entry
SHARED = P()  # the global env-step counter


def one_cpu_device_per_core() -> bool:
    """Ask XLA for one host device per usable core, so that the run axis can be split over the
    cores: one XLA CPU device barely keeps two cores busy at these network sizes. Called by
    `train.main`, `train.run` and the experiments, never by an import. It acts only before JAX's
    backends start and when XLA_FLAGS does not already set the count (yours wins); GPUs and
    TPUs are unaffected. Returns whether it set the flag."""
    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    from jax._src import xla_bridge  # no public "have the backends started?"

    started = getattr(xla_bridge, "backends_are_initialized", lambda: False)()
    if flag in flags or started:
        return False
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    os.environ["XLA_FLAGS"] = f"{flags} {flag}={cores or 1}".strip()
    return True


def device_count(requested: int, runs: int, what: str | None = None) -> int:
    """Devices to split `runs` runs over: `requested`, or with 0 one per run up to all of them.
    On a CPU, in one process, a count that does not divide the runs is met by padding
    (`padded_runs`); elsewhere it must divide them (0: the most that do).
    `what` names the runs in the error (default `seeds=<runs>`)."""
    available = jax.device_count()
    what = what or f"seeds={runs}"
    if jax.process_count() > 1:  # every process must hold some runs, or it has nothing to do
        if (requested not in (0, available)) or runs % available:
            raise ConfigError(f"a run over {jax.process_count()} processes uses all {available} "
                              f"devices: {what} must be a multiple of {available}"
                              + ("" if requested in (0, available) else f" (and devices=0 or {available})"))
        return available
    if jax.default_backend() != "cpu":  # no padding: device 0 would gather every real run
        if requested == 0:
            return max(d for d in range(1, min(available, runs) + 1) if runs % d == 0)
        if requested <= available and runs % requested:
            raise ConfigError(f"{what} must be a multiple of devices={requested} (runs are padded "
                              "over devices on a CPU only)")
    if requested == 0:
        return min(available, runs)
    if requested > available:
        raise ConfigError(f"devices={requested} but only {available} {jax.default_backend()} "
                          "device(s) are available")
    if requested > runs:
        raise ConfigError(f"devices={requested} is more than {what}: a device would train "
                          "only padding")
    return requested


def padded_runs(runs: int, devices: int) -> int:
    """The run axis of the programs: `runs`, then copies of the last run up to a multiple of
    `devices`. Every device then holds as many runs, so that seeds=3 uses both cores of a
    2-core CPU (1.11x the speed of 3 seeds on one device in float32, 1.04x in bfloat16:
    experiments/results/bench_chunks_seeds.md); the copies' results are dropped. Checkpoints
    gather the real runs on the first device: `memory_runs` counts that copy."""
    return -(-runs // devices) * devices


def memory_runs(runs: int, devices: int) -> int:
    """Runs' worth of memory a run needs at its peak: the padded runs, plus the real runs'
    copy a checkpoint gathers when there is padding."""
    padded = padded_runs(runs, devices)
    return padded if padded == runs else padded + runs


def seed_mesh(devices: int) -> Mesh:
    return Mesh(np.array(jax.devices()[:devices]), (SEED_AXIS,))


def per_seed(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PER_SEED)


def shared(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, SHARED)


def over_seeds(fn, mesh: Mesh, in_specs, out_specs):
    """`fn` (batched over seeds) run by each device on its block of seeds.

    Varying-axis checks are off: the loop's `lax.cond` branches mix per-seed values with
    constants (zero metrics of a skipped update), which the check would reject although
    nothing is exchanged between devices.
    """
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
