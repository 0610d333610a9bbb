"""CAT-SAC (Soft Actor-Critic with a Curiosity-Aware entropy Temperature) in JAX.

Importing the package or any module of it changes nothing outside it: no XLA flag, no JAX
backend started. `python -m catsac_jax.train` and `train.run` ask for one CPU device per
core (`sharding.one_cpu_device_per_core`) before JAX's backends start.
"""

import os


def enable_compilation_cache() -> None:
    """Reuse compiled programs across runs (JAX's persistent cache) unless the user chose a
    directory (JAX_COMPILATION_CACHE_DIR); for the command-line tools, not on import."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        import jax

        cache = os.path.join(os.path.expanduser("~"), ".cache", "catsac_jax", "xla")
        jax.config.update("jax_compilation_cache_dir", cache)
