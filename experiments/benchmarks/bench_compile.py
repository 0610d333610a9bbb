"""CPU seconds of the test suite's tiny runs under sets of XLA:CPU flags.

The suite spends most of its CPU time starting processes that compile tiny programs and then
train them for a few hundred steps; tests/conftest.py picks the XLA flags that make that
cheapest. This measures each flag set on the tests' tiny run (`tests/helpers.py: TINY_ARGS`,
SAC and CAT-SAC, 2 seeds, 300 steps) through the command line, with the compilation cache
off so that every process compiles, interleaved over repeats so that drift hits every
variant alike; it prints the median CPU seconds of each (process and children, the whole
command: imports, compiling, training, checkpoints) and the compile line the command prints.

    python experiments/benchmarks/bench_compile.py [--repeats 3] [--env fast] [--variants base suite]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments import machine

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from tests.helpers import tiny_args  # noqa: E402 (after the repository is importable)

COMMON = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
VARIANTS = {
    "base": "",  # two devices and LLVM's least optimisation (tests/conftest.py), in every variant
    "no-xnnpack": "--xla_cpu_use_xnnpack=false",
    "fast-compile": "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE",
    # cheaper, but its fusions differ inside and outside a scan and in MJX's physics, so that
    # two of the suite's bitwise checks of the trainer's programs no longer hold: not used
    "no-fusion-emitters": "--xla_cpu_use_fusion_emitters=false",
}


def child_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def one_run(flags: str, args: list[str], run_dir: str) -> tuple[float, str]:
    """(CPU seconds, the command's `compiled in` line) of one tiny run with `flags`."""
    env = dict(os.environ, XLA_FLAGS=f"{COMMON} {flags}".strip(),
               JAX_ENABLE_COMPILATION_CACHE="false", PYTHONPATH=REPO)
    before = child_cpu_seconds()
    proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", *args, f"run_dir={run_dir}"],
                          env=env, capture_output=True, text=True, cwd=REPO)
    if proc.returncode:
        raise SystemExit(f"error: the run with XLA_FLAGS={flags!r} failed: "
                         f"{proc.stderr.strip().splitlines()[-1:]}")
    compiled = next((line for line in proc.stdout.splitlines() if line.startswith("compiled in")), "")
    return child_cpu_seconds() - before, compiled


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--env", default="fast", help="the tiny run's env (e.g. inverted_pendulum)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    opts = parser.parse_args()
    print(f"{machine.cpu_kind()}; env={opts.env}; {opts.repeats} interleaved repeats; cache off")
    cpu: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(opts.repeats):
            for name in opts.variants:
                for algo in ("sac", "catsac"):
                    args = tiny_args(env=opts.env, algo=algo, seeds=2, total_steps=300,
                                     checkpoint_every=300)
                    seconds, compiled = one_run(VARIANTS[name], args,
                                                os.path.join(tmp, f"{name}-{algo}-{repeat}"))
                    cpu.setdefault((name, algo), []).append(seconds)
                    print(f"  {name:20s} {algo:7s} {seconds:6.1f} CPU s  ({compiled})", flush=True)
    median = {key: statistics.median(values) for key, values in cpu.items()}
    print("\n| flags | SAC CPU s | CAT-SAC CPU s | vs base |\n|---|---|---|---|")
    for name in opts.variants:
        sac, catsac = median[(name, "sac")], median[(name, "catsac")]
        ratio = (f"{(sac + catsac) / (median[('base', 'sac')] + median[('base', 'catsac')]):.2f}x"
                 if "base" in opts.variants else "")
        print(f"| {name}: `{VARIANTS[name] or '(none)'}` | {sac:.1f} | {catsac:.1f} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
