"""Will the run fit? Its memory estimated from one run's shapes times the run count, before
anything is allocated or built per run, against what the host (or each accelerator) has
available; and handing freed heap back."""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import jax

from catsac_jax.config import Config, ConfigError

GIB = 1024.0**3
# Above the TrainState itself: the jax / brax / mujoco runtime and XLA's compilation peak
# (experiments/memory.py: 1.30 GiB for ant SAC, ~0.2 GiB more for CAT-SAC), on the host.
HOST_OVERHEAD_BYTES = int(1.5 * GIB)
# On an accelerator the compiled programs' temporaries at these sizes stay far below this.
DEVICE_OVERHEAD_BYTES = int(0.5 * GIB)


# One run's working set above its state (the temporaries of an update, a curiosity update,
# an evaluation and an env step), as upper bounds of what XLA's compiled programs allocate
# (tests/test_resources.py compares them with `memory_analysis()` of compiled chunks):
# activations and their gradients per sample and hidden unit, in float32 copies, ...
ACTIVATION_COPIES = 16
# ... gradients and optimiser updates as a fraction of the learner's state (parameters, two
# Adam moments and the target critics) ...
GRADIENT_FRACTION = 0.5
# ... and the states of the envs being stepped (the training envs, the evaluation episodes).
ENV_STATE_COPIES = 3


@dataclass(frozen=True)
class Footprint:
    """What one run needs, in bytes, by the key that sets each part (`largest` names the one
    to lower). From shapes only: nothing is allocated and nothing is built per run."""

    state: int  # its TrainState
    buffer: int  # of which: replay buffer and curiosity cache (buffer_size)
    parts: dict  # key -> bytes of the state and working set that grow with it
    partial: bool = False  # only the parts known from the sizes (`from_sizes`)

    @property
    def total(self) -> int:
        return self.state + self.working

    @property
    def working(self) -> int:
        return sum(self.parts.values()) - self.state

    def largest(self) -> str:
        return max(self.parts, key=self.parts.get)


def footprint(cfg: Config, state) -> Footprint:
    """One run's Footprint from its abstract TrainState (`jax.eval_shape`); an evaluation's
    `eval_episodes` envs weigh what as many of its `num_envs` training envs do."""
    buffer = nbytes(state.buffer) + (0 if state.cache is None else nbytes(state.cache))
    per_slot = buffer // cfg.buffer_size
    learner, envs = nbytes(state.learner), nbytes(state.env)
    floats = 4 * ACTIVATION_COPIES
    update = cfg.batch_size * (2 * per_slot + floats * cfg.hidden_size * cfg.hidden_layers)
    if cfg.curiosity != "none":  # its minibatches are gathered at once (loop._curiosity)
        update += cfg.batch_size * (cfg.curiosity_batches * per_slot + floats
                                    * cfg.curiosity_hidden_size * cfg.curiosity_layers)
    other = nbytes(state) - buffer - learner - envs  # keys, counters
    parts = {"buffer_size": buffer + other,
             "hidden_size": learner + int(GRADIENT_FRACTION * learner),
             "batch_size": update,
             "num_envs": envs * (1 + ENV_STATE_COPIES),
             "eval_episodes": envs * cfg.eval_episodes // cfg.num_envs * ENV_STATE_COPIES}
    return Footprint(nbytes(state), buffer, parts)


def from_sizes(cfg: Config, transition_bytes: int, obs_size: int, act_size: int) -> Footprint:
    """A lower bound of one run's Footprint from the sizes alone, before tracing anything
    (which takes seconds): its replay buffer and the weight matrices of its networks (actor
    and twin critics with their two Adam moments, the target critics)."""
    h, deep = cfg.hidden_size, (cfg.hidden_layers - 1) * cfg.hidden_size ** 2
    actor, critic = obs_size * h + deep, 2 * ((obs_size + act_size) * h + deep)
    weights = 4 * (3 * actor + 4 * critic)
    buffer = cfg.buffer_size * transition_bytes
    return Footprint(buffer + weights, buffer, {"buffer_size": buffer, "hidden_size": weights},
                     partial=True)


@dataclass(frozen=True)
class Estimate:
    per_run: Footprint
    runs: int
    devices: int
    platform: str
    needed_bytes: int  # per device on an accelerator; the whole process on a CPU
    available_bytes: int | None  # None where it cannot be read

    def line(self) -> str:
        where = ("host RAM" if self.platform == "cpu"
                 else f"memory on each of {self.devices} {self.platform} device(s)")
        have = "unknown" if self.available_bytes is None else f"{self.available_bytes / GIB:.1f} GiB"
        per_run = self.per_run
        if per_run.partial:  # from the sizes alone
            return (f"needs at least ~{self.needed_bytes / GIB:.1f} GiB of {where} (replay "
                    f"buffers {self.runs * per_run.buffer / GIB:.2f} GiB and network weights "
                    f"{self.runs * per_run.parts['hidden_size'] / GIB:.2f} GiB alone, plus runtime "
                    f"and compilation); available: {have}")
        return (f"needs ~{self.needed_bytes / GIB:.1f} GiB of {where} (training state "
                f"{self.runs * per_run.state / GIB:.2f} GiB, of which replay buffers "
                f"{self.runs * per_run.buffer / GIB:.2f} GiB; working set "
                f"{self.runs * per_run.working / GIB:.2f} GiB; plus runtime and compilation); "
                f"available: {have}")


def nbytes(tree) -> int:
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(tree))


CPUINFO = "/proc/cpuinfo"


def cpu_info(path: str = CPUINFO) -> dict[str, str]:
    """The first processor's `key: value` lines of /proc/cpuinfo ({} where there is none)."""
    fields: dict[str, str] = {}
    try:
        with open(path) as fh:
            for line in fh:
                if not line.strip():
                    break
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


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


def estimate(per_run: Footprint, runs: int, devices: int) -> Estimate:
    """The whole run's memory: `runs` times one run's Footprint (the runs train at once)."""
    total = per_run.total * runs
    platform = jax.default_backend()
    if platform == "cpu":
        # this host's share: in a multi-process run each process holds its devices' runs
        needed, available = total // jax.process_count() + HOST_OVERHEAD_BYTES, _host_available()
    else:
        needed = total // devices + DEVICE_OVERHEAD_BYTES
        stats = jax.devices()[0].memory_stats() or {}
        available = stats.get("bytes_limit")
    return Estimate(per_run, runs, devices, platform, needed, available)


def check_fits(est: Estimate, runs_phrase: str) -> None:
    """ConfigError naming the key that takes most of the memory (and the run count, when there
    are several runs) when the estimate exceeds what is available."""
    if est.available_bytes is None or est.needed_bytes <= est.available_bytes:
        return
    largest = est.per_run.largest()
    share = est.per_run.parts[largest] / max(est.per_run.total, 1)
    what = f"{largest} sets {share:.0%} of each run's {est.per_run.total / GIB:.3g} GiB"
    if est.runs > 1:
        what += f", times {runs_phrase}"
    more = "" if est.platform == "cpu" else ", or use more devices"
    raise ConfigError(f"the run does not fit: it {est.line()}; {what}: lower it{more}, or set "
                      "memory_check=false to try anyway")


def release_freed_memory() -> None:
    """Hand the heap that compilation freed back to the OS (glibc keeps it otherwise, and the
    resident size stays at the compile peak for the whole run); a no-op without glibc."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
