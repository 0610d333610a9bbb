"""Interleaved training chunks: several configs' real training programs in one process, their
1000-step chunks alternating A B C A B C ... past the random phase, so that this noisy
machine's drift (whole-run repeats minutes apart differed by up to 1.7x here) hits every
variant alike. Reports, per variant, the median env-steps/s per seed and the median over
rounds of its time ratio to the first variant in the same round.

    python experiments/benchmarks/bench_chunks.py [--variants "algo=sac" "algo=sac precision=bfloat16"] \\
        [--env ant] [--seeds 1] [--rounds 9] [--set KEY=VALUE ...] [--out FILE]

The default variants (`make bench-chunks`) are float32 SAC and CAT-SAC and bfloat16 SAC, on
every CPU (which precision is faster differs by CPU kind); two float32 programs compiled in ~3
minutes on a 2-core AMD EPYC and took ~6 in all, before bfloat16 joined the defaults. A round
that lost over 1% of its CPU time to steal is run again (up to --rounds times).

Each variant is a space-separated list of keys over the paper's defaults (and --set); all
share env, learning_starts and eval_every, and --seeds unless a variant sets `seeds=`
(ratios are then of whole chunks, aggregate over the variant's seeds). No evaluation runs
between chunks.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from catsac_jax import enable_compilation_cache, envs
from catsac_jax.config import Config, check_loop_sizes, resolve
from catsac_jax.host import cli, programs
from catsac_jax.loop import sharding
from experiments import machine, revision


def _program(cfg: Config):
    """(compiled chunk, its initial state, its env-step counter) of a fresh run of `cfg`."""
    env = envs.from_config(cfg)
    progs = programs.build(cfg, env)
    inputs = programs.run_inputs(cfg, progs)
    chunk, _ = programs.compile_all(progs, programs.abstract_state(progs, inputs))
    state = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs)
    return chunk, state, jax.device_put(jnp.asarray(0, jnp.int32), progs.shared)


def main() -> None:
    commit = revision.stamp()  # the code that makes the figures: taken before they are made
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = ["algo=sac", "algo=catsac", "algo=sac precision=bfloat16"]  # bf16 on every CPU
    parser.add_argument("--variants", nargs="+", default=default)
    parser.add_argument("--env", default="ant")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--learning-starts", type=int, default=5000)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", help="also write the table (with command, commit, date) here")
    args = parser.parse_args()
    sharding.one_cpu_device_per_core()
    enable_compilation_cache()

    variants, seed_counts = {}, {}
    for text in args.variants:
        keys, given = cli.parse_args(args.set + text.split())
        cfg = Config(**{"seeds": args.seeds} | {k: getattr(keys, k) for k in given} | {
            "env": args.env, "learning_starts": args.learning_starts,
            # Room for the warm chunk, the rounds and as many rounds again run a second time.
            "total_steps": args.learning_starts + (2 * args.rounds + 1) * 1000, "eval_every": 1000,
            "checkpoint_every": 1000})
        cfg = resolve(cfg)
        check_loop_sizes(cfg)
        variants[text] = _program(cfg)
        seed_counts[text] = cfg.seeds
        print(f"compiled {text}", flush=True)

    state = {name: (s, t) for name, (_, s, t) in variants.items()}
    chunk = {name: c for name, (c, _, _) in variants.items()}
    # The random phase and one learning chunk (warm), not timed.
    for name in variants:
        s, t = state[name]
        while int(t) < args.learning_starts + 1000:
            s, t, _ = chunk[name](s, t)
        state[name] = (jax.block_until_ready(s), t)

    seconds = {name: [] for name in variants}
    steals, repeated = [], 0
    while len(steals) < args.rounds:
        before = machine.cpu_ticks()
        times = {}
        for name in variants:
            s, t = state[name]
            start = time.perf_counter()
            s, t, _ = chunk[name](s, t)
            jax.block_until_ready(s)
            times[name] = time.perf_counter() - start
            state[name] = (s, t)
        steal = machine.steal_share(before, machine.cpu_ticks())
        if steal > machine.STEAL_LIMIT and repeated < args.rounds:
            repeated += 1
            print(f"round with {steal:.1%} of the CPU time stolen: running it again", flush=True)
            continue
        steals.append(steal)
        for name, value in times.items():
            seconds[name].append(value)

    first = args.variants[0]
    command = " ".join(["python", "experiments/benchmarks/bench_chunks.py"]
                       + [f'"{a}"' if " " in a else a for a in sys.argv[1:]])
    lines = [f"_Made by `{command}`, commit {commit}, {datetime.date.today()}, "
             f"{machine.cpu_kind()} (amx_bf16 {'yes' if machine.has_amx() else 'no'}); "
             f"{args.env}, {args.seeds} seed(s) unless set, {args.rounds} interleaved 1000-step "
             f"chunks per variant from step {args.learning_starts + 1000}, "
             f"{jax.device_count()} devices; CPU steal per kept round at most {max(steals):.1%} "
             f"({repeated} round(s) with more run again)._", "",
             f"| variant | env-steps/s per seed (median) | aggregate env-steps/s | time ratio to "
             f"`{first}` (median of rounds) | chunks (s) |", "|---|---|---|---|---|"]
    for name, values in seconds.items():
        ratio = statistics.median(a / b for a, b in zip(values, seconds[first], strict=True))
        per_seed = 1000 / statistics.median(values)
        lines.append(f"| `{name}` | {per_seed:.1f} | {per_seed * seed_counts[name]:.1f} | {ratio:.3f} | "
                     f"{', '.join(f'{v:.2f}' for v in values)} |")
    table = "\n".join(lines) + "\n"
    print("\n" + table)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            fh.write("# Interleaved training chunks (`experiments/benchmarks/bench_chunks.py`)\n\n" + table)


if __name__ == "__main__":
    main()
