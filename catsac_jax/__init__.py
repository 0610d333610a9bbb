"""CAT-SAC (Soft Actor-Critic with a Curiosity-Aware entropy Temperature) in JAX.

On a CPU, XLA shows one device however many cores there are, and one device barely keeps
two cores busy at these network sizes. Imported before jax, this package asks XLA for one
host device per usable core, so that the seed axis can be sharded over the cores
(`catsac_jax.sharding`). An explicit `--xla_force_host_platform_device_count` in XLA_FLAGS
wins; GPUs and TPUs are unaffected.
"""

import os
import sys


def _one_host_device_per_core() -> None:
    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    if "jax" in sys.modules or flag in flags:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    os.environ["XLA_FLAGS"] = f"{flags} {flag}={cores or 1}".strip()


_one_host_device_per_core()


def enable_compilation_cache() -> None:
    """Reuse compiled programs across runs (JAX's persistent cache) unless the user chose a
    directory (JAX_COMPILATION_CACHE_DIR); for the command-line tools, not on import."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        import jax

        cache = os.path.join(os.path.expanduser("~"), ".cache", "catsac_jax", "xla")
        jax.config.update("jax_compilation_cache_dir", cache)
