"""Several processes (hosts) as one run: `jax.distributed.initialize` when a multi-process launch
is detected (`launch`), and the few host-side helpers the trainer needs then.

Every process runs the same command; the seed axis spans all their devices; process 0 writes
metrics, TensorBoard and summaries; every process writes its shards of each checkpoint
(orbax), so `run_dir` must be on a filesystem all hosts share.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils

from catsac_jax.host import launch
from catsac_jax.host.stops import RunStopped


def initialize_if_launched() -> bool:
    """`jax.distributed.initialize()` for a detected multi-process launch (before anything else
    touches JAX's backends); returns whether it did. CPU processes exchange data over gloo.
    LaunchError, before JAX is touched, if the launch variables are inconsistent."""
    if not launch.launched():
        return False
    joined = launch.coordinator()
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU only; GPUs use NCCL
    if joined:
        address, count, index = joined
        jax.distributed.initialize(address, num_processes=count, process_id=index)
    else:
        jax.distributed.initialize()  # SLURM / Open MPI: JAX reads the launcher's variables
    return True


def is_lead() -> bool:
    """The process that writes the run's files other than checkpoint shards."""
    return jax.process_index() == 0


def fetch(tree):
    """Per-run arrays (sharded over every process's devices) as host NumPy arrays, whole."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def max_over_processes(value: int) -> int:
    """The largest of every process's `value`, on every process (e.g. a stop signal that one
    process received: all must stop at the same chunk)."""
    if jax.process_count() == 1:
        return value
    return int(np.max(multihost_utils.process_allgather(np.int32(value))))


def on_every_process(action, *args, lead_only: bool = False) -> None:
    """Run `action(*args)` (on process 0 only if `lead_only`); if it raises on any process, every
    process stops, so that none waits forever at the next collective. One process: just run."""
    error = None
    if not lead_only or is_lead():
        try:
            action(*args)
        except Exception as err:
            error = err
    if max_over_processes(int(error is not None)):
        if error is not None:
            raise error
        raise RunStopped("another process of this multi-process run stopped with an error (see "
                         "its output)", 1)


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)
