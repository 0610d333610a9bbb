"""Which CPU a timing was taken on. lscpu's model name alone does not tell this project's
machines apart: "AMD EPYC" has been a Zen 3 with AVX2 only and a Zen 4 with AVX512-BF16, and
the same program runs at very different speeds on the two. So timings record `cpu_kind()`:
the model name, the family and model numbers, and the widest vector or matrix unit.
Standard library only: the SBX worker of gym_baseline.py imports it in a venv without
catsac_jax (whose runs read the same file: `catsac_jax.resources.cpu_info`)."""

from __future__ import annotations

import platform

# The flag that names each unit, widest first (what bfloat16 matmuls can run on).
UNITS = (("amx_bf16", "AMX-BF16"), ("avx512_bf16", "AVX512-BF16"), ("avx512f", "AVX-512"),
         ("avx2", "AVX2"))


CPUINFO = "/proc/cpuinfo"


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


def cpu_kind(path: str = CPUINFO) -> str:
    """E.g. "AMD EPYC (family 25 model 1, AVX2)": timings compare only on the same kind."""
    info = _cpuinfo(path)
    flags = set(info.get("flags", "").split())
    unit = next((name for flag, name in UNITS if flag in flags), None)
    details = [f"family {info['cpu family']} model {info['model']}"
               if "cpu family" in info and "model" in info else None, unit]
    details = [d for d in details if d]
    return cpu_model(path) + (f" ({', '.join(details)})" if details else "")


if __name__ == "__main__":
    print(cpu_kind())
