"""Will the run fit? Its memory estimated from one run's shapes times the run count, before
anything is allocated or built per run, against what the host (or each accelerator) has
available; and handing freed heap back."""

from __future__ import annotations

import ctypes
import math
import os
from dataclasses import dataclass

import jax

from catsac_jax.config import Config, ConfigError

GIB = 1024.0**3
# Above the TrainState itself: the jax / brax / mujoco runtime and XLA's compilation peak
# (experiments/benchmarks/memory.py: 1.30 GiB for ant SAC, ~0.2 GiB more for CAT-SAC), on the host.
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
    available_from: str = ""  # what bounds it where that is not the machine itself (a cgroup)

    def line(self) -> str:
        where = ("host RAM" if self.platform == "cpu"
                 else f"memory on each of {self.devices} {self.platform} device(s)")
        have = "unknown" if self.available_bytes is None else f"{self.available_bytes / GIB:.1f} GiB"
        if self.available_from:
            have += f" ({self.available_from})"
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


# A cgroup v1 memory limit at or above this is "no limit" (the kernel writes 2^63 rounded to
# pages); v2 writes "max".
UNLIMITED = 1 << 60


@dataclass(frozen=True)
class CgroupLimit:
    limit: int
    usage: int
    path: str  # the file the limit was read from

    @property
    def headroom(self) -> int:
        return self.limit - self.usage


def _mounts(mountinfo: str) -> list[tuple[str, str, str, set[str]]]:
    """(fstype, mount point, the hierarchy's path mounted there, super options) of every
    cgroup and cgroup2 mount in /proc/self/mountinfo."""
    out = []
    try:
        with open(mountinfo) as fh:
            lines = fh.read().splitlines()
    except OSError:
        return out
    for line in lines:
        left, sep, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if sep and len(fields) >= 5 and len(tail) >= 3 and tail[0] in ("cgroup", "cgroup2"):
            out.append((tail[0], fields[4], fields[3], set(tail[2].split(","))))
    return out


def cgroup_limits(proc_cgroup: str = "/proc/self/cgroup",
                  mountinfo: str = "/proc/self/mountinfo") -> list[CgroupLimit]:
    """The memory limits over this process: of its own cgroup and of every cgroup above it
    up to the mounted hierarchy's root, for cgroup v2 (memory.max, memory.current) and v1's
    memory controller (memory.limit_in_bytes, memory.usage_in_bytes). A container, a SLURM job
    with --mem or a Kubernetes limit puts the process in such a cgroup; the machine's root
    cgroup itself is usually unlimited."""
    try:
        with open(proc_cgroup) as fh:
            entries = [line.strip().split(":", 2) for line in fh if line.count(":") >= 2]
    except OSError:
        return []
    limits = []
    for fstype, point, mount_root, options in _mounts(mountinfo):
        v2 = fstype == "cgroup2"
        if not v2 and "memory" not in options:
            continue
        mine = [path for hid, controllers, path in entries
                if (v2 and hid == "0" and controllers == "") or
                (not v2 and "memory" in controllers.split(","))]
        if not mine:
            continue
        relative = os.path.relpath(mine[0], mount_root) if mine[0].startswith(mount_root) else "."
        if relative.startswith(".."):  # the process's cgroup is not under this mount
            continue
        limit_name, usage_name = (("memory.max", "memory.current") if v2 else
                                  ("memory.limit_in_bytes", "memory.usage_in_bytes"))
        directory = os.path.normpath(os.path.join(point, relative))
        while True:
            limit_file = os.path.join(directory, limit_name)
            try:
                with open(limit_file) as fh:
                    text = fh.read().strip()
                with open(os.path.join(directory, usage_name)) as fh:
                    usage = int(fh.read().strip())
                if text.isdigit() and int(text) < UNLIMITED:
                    limits.append(CgroupLimit(int(text), usage, limit_file))
            except (OSError, ValueError):
                pass
            if os.path.normpath(directory) == os.path.normpath(point):
                break
            directory = os.path.dirname(directory)
    return limits


def _host_available(meminfo: str = "/proc/meminfo", proc_cgroup: str = "/proc/self/cgroup",
                    mountinfo: str = "/proc/self/mountinfo") -> tuple[int | None, str]:
    """(memory this process could still use plus what it already holds, what bounds it): the
    smaller of the kernel's MemAvailable and the headroom under every memory limit of the
    cgroups the process is in (`cgroup_limits`; the smallest wins), and "" or the limit that
    bound it."""
    try:
        with open(meminfo) as fh:
            info = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in fh}
        available = info["MemAvailable"]
        with open("/proc/self/status") as fh:
            rss = next(int(line.split()[1]) * 1024 for line in fh if line.startswith("VmRSS:"))
    except (OSError, KeyError, StopIteration, ValueError):
        return None, ""
    available, source = max(available, 0) + rss, ""
    for limit in cgroup_limits(proc_cgroup, mountinfo):
        # what the process holds is counted in the cgroup's usage too (never above its limit)
        under = min(max(limit.headroom, 0) + rss, limit.limit)
        if under < available:
            available = under
            source = f"the memory limit of {limit.limit / GIB:.1f} GiB in {limit.path}"
    return available, source


def estimate(per_run: Footprint, runs: int, devices: int) -> Estimate:
    """The whole run's memory: `runs` times one run's Footprint (the runs train at once)."""
    total = per_run.total * runs
    platform = jax.default_backend()
    if platform == "cpu":
        # this host's share: in a multi-process run each process holds its devices' runs
        needed = total // jax.process_count() + HOST_OVERHEAD_BYTES
        available, source = _host_available()
    else:
        needed = total // devices + DEVICE_OVERHEAD_BYTES
        stats = jax.devices()[0].memory_stats() or {}
        available, source = stats.get("bytes_limit"), ""
    return Estimate(per_run, runs, devices, platform, needed, available, source)


def check_fits(est: Estimate, runs_phrase: str, resuming: bool = False) -> None:
    """ConfigError naming the key that takes most of the memory (and the run count, when there
    are several runs) when the estimate exceeds what is available; for a resume, which keeps
    its sizes, what it can change instead."""
    if est.available_bytes is None or est.needed_bytes <= est.available_bytes:
        return
    largest = est.per_run.largest()
    share = est.per_run.parts[largest] / max(est.per_run.total, 1)
    what = f"{largest} sets {share:.0%} of each run's {est.per_run.total / GIB:.3g} GiB"
    if est.runs > 1:
        what += f", times {runs_phrase}"
    more = "" if est.platform == "cpu" else ", or use more devices"
    fix = ("a resume keeps the run's sizes: free memory (other processes)" if resuming
           else "lower it")
    raise ConfigError(f"the run does not fit: it {est.line()}; {what}: {fix}{more}, or set "
                      "memory_check=false to try anyway")


def release_freed_memory() -> None:
    """Hand the heap that compilation freed back to the OS (glibc keeps it otherwise, and the
    resident size stays at the compile peak for the whole run); a no-op without glibc."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
