"""Will the run fit? Its memory estimated from the state's shapes, before anything is allocated,
against what the host (or each accelerator) has available; and handing freed heap back."""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import jax

from catsac_jax.config import ConfigError

GIB = 1024.0**3
# Above the TrainState itself: the jax / brax / mujoco runtime and XLA's compilation peak
# (experiments/memory.py: 1.30 GiB for ant SAC, ~0.2 GiB more for CAT-SAC), on the host.
HOST_OVERHEAD_BYTES = int(1.5 * GIB)
# On an accelerator the compiled programs' temporaries at these sizes stay far below this.
DEVICE_OVERHEAD_BYTES = int(0.5 * GIB)


@dataclass(frozen=True)
class Estimate:
    state_bytes: int  # the whole TrainState, all seeds
    buffer_bytes: int  # its replay buffers (and curiosity caches)
    devices: int
    platform: str
    needed_bytes: int  # per device on an accelerator; the whole process on a CPU
    available_bytes: int | None  # None where it cannot be read

    def line(self) -> str:
        where = ("host RAM" if self.platform == "cpu"
                 else f"memory on each of {self.devices} {self.platform} device(s)")
        have = "unknown" if self.available_bytes is None else f"{self.available_bytes / GIB:.1f} GiB"
        return (f"needs ~{self.needed_bytes / GIB:.1f} GiB of {where} (training state "
                f"{self.state_bytes / GIB:.2f} GiB, of which replay buffers "
                f"{self.buffer_bytes / GIB:.2f} GiB, plus runtime and compilation); available: {have}")


def _nbytes(tree) -> int:
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(tree))


def _host_available() -> int | None:
    """Memory this process could still use, plus what it already holds: the smaller of the
    kernel's MemAvailable and the cgroup limit (containers, batch schedulers)."""
    try:
        with open("/proc/meminfo") as fh:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in fh}
        available = info["MemAvailable"]
        with open("/proc/self/status") as fh:
            rss = next(int(line.split()[1]) * 1024 for line in fh if line.startswith("VmRSS:"))
    except (OSError, KeyError, StopIteration, ValueError):
        return None
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_file) as fh:
                limit = fh.read().strip()
            with open(usage_file) as fh:
                usage = int(fh.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit():
            available = min(available, int(limit) - usage)
        break
    return max(available, 0) + rss


def estimate(state_shapes, devices: int) -> Estimate:
    """From `jax.eval_shape` of the initial TrainState (nothing allocated)."""
    state_bytes, buffer_bytes = _nbytes(state_shapes), _nbytes(state_shapes.buffer)
    if state_shapes.cache is not None:
        buffer_bytes += _nbytes(state_shapes.cache)
    platform = jax.default_backend()
    if platform == "cpu":
        # this host's share: in a multi-process run each process holds its devices' runs
        local = state_bytes // jax.process_count()
        needed, available = local + HOST_OVERHEAD_BYTES, _host_available()
    else:
        needed = state_bytes // devices + DEVICE_OVERHEAD_BYTES
        stats = jax.devices()[0].memory_stats() or {}
        available = stats.get("bytes_limit")
    return Estimate(state_bytes, buffer_bytes, devices, platform, needed, available)


def check_fits(est: Estimate) -> None:
    """ConfigError naming the keys to lower when the estimate exceeds what is available."""
    if est.available_bytes is not None and est.needed_bytes > est.available_bytes:
        more = "" if est.platform == "cpu" else ", or use more devices"
        raise ConfigError(f"the run does not fit: it {est.line()}; lower buffer_size (or seeds, "
                          f"num_envs){more}, or set memory_check=false to try anyway")


def release_freed_memory() -> None:
    """Hand the heap that compilation freed back to the OS (glibc keeps it otherwise, and the
    resident size stays at the compile peak for the whole run); a no-op without glibc."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
