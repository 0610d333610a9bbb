"""Which CPU a timing was taken on. lscpu's model name alone does not tell this project's
machines apart: "AMD EPYC" has been one of family 25 with AVX2 only and ones of families 25 and
26 with AVX512-BF16, and the same program runs at very different speeds on them. So timings
record `cpu_kind()`, which is also how the docs name a machine: the model name, the family and
model numbers, and the widest vector or matrix unit, e.g. "AMD EPYC (family 25 model 1, AVX2)".
Standard library only: the SBX worker of gym_baseline.py imports it in a venv without
catsac_jax (whose runs read the same file: `catsac_jax.host.resources.cpu_info`)."""

from __future__ import annotations

import platform

# The flag that names each unit, widest first (what bfloat16 matmuls can run on).
UNITS = (("amx_bf16", "AMX-BF16"), ("avx512_bf16", "AVX512-BF16"), ("avx512f", "AVX-512"),
         ("avx2", "AVX2"))


CPUINFO = "/proc/cpuinfo"
PROC_STAT = "/proc/stat"
# A timed run or round that lost more than this share of its CPU time to the hypervisor
# (steal) is run again: the machines are shared, and steal makes one variant look slow.
STEAL_LIMIT = 0.01


def _cpuinfo(path: str = CPUINFO) -> dict[str, str]:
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


def cpu_model(path: str = CPUINFO) -> str:
    """lscpu's model name, else the architecture."""
    return _cpuinfo(path).get("model name") or platform.machine()


def cpu_flags(path: str = CPUINFO) -> set[str]:
    """The first processor's CPU flags (empty where unknown)."""
    return set(_cpuinfo(path).get("flags", "").split())


def has_amx(path: str = CPUINFO) -> bool:
    """Whether this CPU has AMX's bfloat16 units (recorded beside timings; whether bfloat16 is
    the faster precision is measured, not read from a flag: catsac_jax.host.precision_probe)."""
    return "amx_bf16" in cpu_flags(path)


def cpu_ticks(path: str = PROC_STAT) -> tuple[int, int]:
    """(steal, total) clock ticks of all CPUs since boot; (0, 0) where /proc/stat is missing."""
    try:
        with open(path) as fh:
            values = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    # user nice system idle iowait irq softirq steal guest guest_nice: guest time is already
    # counted in user and nice.
    return (values[7] if len(values) > 7 else 0), sum(values[:8])


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Share of the CPU time between two `cpu_ticks()` readings that was stolen."""
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total > 0 else 0.0


def cpu_kind(path: str = CPUINFO) -> str:
    """E.g. "AMD EPYC (family 25 model 1, AVX2)": timings compare only on the same kind."""
    info = _cpuinfo(path)
    flags = cpu_flags(path)
    unit = next((name for flag, name in UNITS if flag in flags), None)
    details = [f"family {info['cpu family']} model {info['model']}"
               if "cpu family" in info and "model" in info else None, unit]
    details = [d for d in details if d]
    return cpu_model(path) + (f" ({', '.join(details)})" if details else "")


if __name__ == "__main__":
    print(cpu_kind())
