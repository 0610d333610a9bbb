"""CAT-SAC (Soft Actor-Critic with a Curiosity-Aware entropy Temperature) in JAX.

The folders are the layers (docs/architecture.md): `algo/` the pure algorithm, `envs/` and
`loop/` what runs compiled, `host/` and `rundir/` the host side of a run, `tools/` the tools;
`config`, the commands `train`, `plot`, `render` and `evaluate`, and `policy`, at the top.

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


# Where the modules of the flat layout (before the layer folders) went: `from catsac_jax import
# learner` in a user's script still finds it, with a warning naming the new place.
_MOVED = {
    **{m: f"algo.{m}" for m in ("transition", "precision", "networks", "distributions", "optim",
                                "buffer", "temperature", "curiosity", "losses", "learner")},
    "gym_envs": "envs.gym", "anchors": "envs.anchors", "sharding": "loop.sharding",
    "checkpoints": "rundir.checkpoints", "lifecycle": "rundir.lifecycle",
    **{m: f"host.{m}" for m in ("stops", "metrics_log", "resources", "launch", "distributed",
                                "programs", "cli")},
    "viewer": "tools.viewer", "swiss_roll": "tools.swiss_roll",
}


def __getattr__(name: str):
    if name not in _MOVED:
        raise AttributeError(f"module 'catsac_jax' has no attribute {name!r}")
    import importlib
    import warnings

    warnings.warn(f"catsac_jax.{name} is now catsac_jax.{_MOVED[name]}", DeprecationWarning,
                  stacklevel=2)
    module = globals()[name] = importlib.import_module(f"catsac_jax.{_MOVED[name]}")
    return module
