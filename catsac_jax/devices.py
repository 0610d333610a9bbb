"""`python -m catsac_jax.devices [--require gpu]`: what a run here would train on. Prints jax's
backend, its devices (with the memory the allocator offers a GPU) and the versions of jax, jaxlib
and any CUDA plugin, and says in one line when a plugin does not match jaxlib (the usual reason
a GPU is not seen). `--require gpu` exits 1 with one line on stderr where no GPU is seen: for
scripts that must not fall back to the CPU silently.
"""

from __future__ import annotations

import sys
from importlib import metadata

PLUGINS = ("jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "jax-cuda13-pjrt")
INSTALL = ('pip install "catsac_jax[cuda12]" -c requirements.lock (or [cuda13]; `make install-gpu` '
           "in a checkout): docs/install.md")
USAGE = "usage: python -m catsac_jax.devices [--require gpu]"


def versions() -> dict[str, str]:
    """Installed versions of jax, jaxlib and the CUDA plugins (those that are installed)."""
    found = {}
    for name in ("jax", "jaxlib", *PLUGINS):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return found


def plugin_mismatch(found: dict[str, str]) -> str | None:
    """The line that says which CUDA plugin does not match jaxlib's version, or None."""
    jaxlib = found.get("jaxlib")
    wrong = [f"{name} {version}" for name, version in found.items()
             if name in PLUGINS and jaxlib and version != jaxlib]
    if not wrong:
        return None
    return (f"{', '.join(wrong)} does not match jaxlib {jaxlib}: jax then ignores it; install "
            f"the plugin of jaxlib's version ({INSTALL})")


def _gib(n: int | None) -> str:
    return f"{n / 2**30:.1f} GiB" if n else "unknown"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv not in ([], ["--require", "gpu"]):
        print(f"error: {USAGE}", file=sys.stderr)
        return 2
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()  # the CPU devices a run gets, not jax's default single one
    import jax

    found = versions()
    backend = jax.default_backend()
    devices = jax.devices()
    print(f"backend: {backend}, {len(devices)} device(s)"
          + (" (one per core, as a run splits its seeds)" if backend == "cpu" else ""))
    if backend != "cpu":
        for device in devices:
            memory = _gib((device.memory_stats() or {}).get("bytes_limit"))
            print(f"  {device.id}: {device.device_kind}, memory {memory}")
    print("versions: " + ", ".join(f"{name} {version}" for name, version in found.items()))
    mismatch = plugin_mismatch(found)
    if mismatch:
        print(f"warning: {mismatch}")
    if argv and backend != "gpu":
        print(f"error: no GPU is seen (backend {backend}); "
              + (mismatch if mismatch else f"for one: {INSTALL}"), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
