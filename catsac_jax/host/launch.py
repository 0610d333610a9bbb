"""Which multi-process launch this process belongs to, read from its environment alone (no JAX
import: the command line checks it before its imports, `distributed` joins the launch).

Detected launches: JAX's own variables (JAX_COORDINATOR_ADDRESS, with JAX_NUM_PROCESSES and
JAX_PROCESS_ID), or a SLURM job step (`srun`) or Open MPI job of more than one task, whose
variables JAX reads itself.
"""

from __future__ import annotations

import os

COORDINATOR = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES = "JAX_NUM_PROCESSES"
PROCESS_ID = "JAX_PROCESS_ID"


class LaunchError(ValueError):
    """Inconsistent launch variables; the message is one line."""


def _tasks(variable: str) -> int:
    try:
        return int(os.environ.get(variable, "1"))
    except ValueError:
        return 1


def launched() -> bool:
    """Whether this process is one of several of a launch JAX can join. For SLURM, a job step of
    several tasks (`srun`): the batch script of a many-task job is a single process."""
    return (COORDINATOR in os.environ or _tasks("SLURM_STEP_NUM_TASKS") > 1
            or _tasks("OMPI_COMM_WORLD_SIZE") > 1)


def coordinator() -> tuple[str, int, int] | None:
    """(address, process count, this process's index) from JAX's variables, None if they are
    not set (one process, or a SLURM / Open MPI launch). LaunchError if only some are set or
    the numbers are not integers."""
    if COORDINATOR not in os.environ:
        return None
    missing = [v for v in (NUM_PROCESSES, PROCESS_ID) if v not in os.environ]
    if missing:
        verb = "is" if len(missing) == 1 else "are"
        raise LaunchError(f"{COORDINATOR} is set but {' and '.join(missing)} {verb} not: set all "
                          "three (or none, to train in one process)")
    try:
        return os.environ[COORDINATOR], int(os.environ[NUM_PROCESSES]), int(os.environ[PROCESS_ID])
    except ValueError:
        raise LaunchError(f"{NUM_PROCESSES} and {PROCESS_ID} must be integers") from None
