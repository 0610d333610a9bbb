"""Where a run's host memory goes: resident set size after each phase of a real run, the peak,
and XLA's own accounting of the compiled chunk.

    python experiments/benchmarks/memory.py --algo sac            # ant/mjx, 1 seed, buffer 1e6
    make bench-memory                                  # the same, written to results/memory.md

The target is peak RSS <= raw replay-buffer bytes + 1.5 GiB.
"""

from __future__ import annotations

import argparse
import datetime
import os
import resource
import sys
import time

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments import revision

MIB = 1024.0 * 1024.0


def _rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    commit = revision.stamp()  # the code that makes the figures: taken before they are made
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ant")
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", help="also write the report, whole, to this markdown file")
    args = parser.parse_args()
    phases = []

    def mark(name):
        phases.append((name, _rss_mib(), _peak_mib()))

    mark("python")
    import jax
    import jax.numpy as jnp

    from catsac_jax import envs
    from catsac_jax.config import Config
    from catsac_jax.host import cli, programs
    from catsac_jax.loop import sharding
    from catsac_jax.rundir import lifecycle

    sharding.one_cpu_device_per_core()  # as train.run does
    mark("imports (jax, brax, mujoco)")
    extra, given = cli.parse_args(args.set)
    cfg = lifecycle.check_config(Config(**{**{k: getattr(extra, k) for k in given}, "env": args.env,
                                       "algo": args.algo, "seeds": args.seeds,
                                       "buffer_size": args.buffer_size, "learning_starts": 1000,
                                       "eval_every": 1000}))
    env = envs.from_config(cfg)
    progs = programs.build(cfg, env)
    mark("env made")
    inputs = programs.run_inputs(cfg, progs)
    # The order of train.run: compile from shapes first, then build the state.
    chunk, evaluate = programs.compile_all(progs, programs.abstract_state(progs, inputs))
    mark("chunk and evaluation compiled (heap trimmed)")
    state = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs)
    jax.block_until_ready(state)
    mark("state initialised")
    t = jax.device_put(jnp.int32(0), progs.shared)
    for i in range(3):  # random phase, then two learning chunks
        start = time.time()
        state, t, _ = chunk(state, t)
        jax.block_until_ready(t)
        mark(f"chunk {i + 1} ({'learning' if i else 'random phase'}, {time.time() - start:.1f} s)")
    jax.block_until_ready(evaluate(state, t))
    mark("evaluation")

    buffer_mib = sum(x.nbytes for x in jax.tree.leaves(state.buffer)) / MIB
    state_mib = sum(x.nbytes for x in jax.tree.leaves(state)) / MIB
    memory = chunk.memory_analysis()
    lines = [f"config: env={cfg.env} algo={cfg.algo} seeds={cfg.seeds} buffer_size={cfg.buffer_size} "
             f"curiosity_cache={cfg.curiosity_cache}; jax {jax.__version__}, {jax.devices()[0].platform}",
             "", "| phase | RSS MiB | peak RSS so far MiB |", "|---|---|---|"]
    lines += [f"| {name} | {rss:.0f} | {peak:.0f} |" for name, rss, peak in phases]
    lines += ["", f"replay buffer {buffer_mib:.0f} MiB; whole TrainState {state_mib:.0f} MiB"]
    if memory is not None:
        lines.append(f"compiled chunk: arguments {memory.argument_size_in_bytes / MIB:.0f} MiB, "
                     f"outputs {memory.output_size_in_bytes / MIB:.0f} MiB, aliased (donated) "
                     f"{memory.alias_size_in_bytes / MIB:.0f} MiB, temporaries "
                     f"{memory.temp_size_in_bytes / MIB:.0f} MiB")
    lines.append(f"peak RSS {_peak_mib():.0f} MiB = buffer + {(_peak_mib() - buffer_mib) / 1024:.2f} GiB "
                 f"(target: buffer + 1.5 GiB = {buffer_mib + 1536:.0f} MiB)")
    print("\n".join(lines))
    if args.out:
        head = ["# Host memory of a run, by phase (`make bench-memory`)", "",
                f"_Made by `python experiments/benchmarks/memory.py {' '.join(sys.argv[1:])}`, "
                                f"commit {commit}, "
                f"{datetime.date.today()}, {os.cpu_count()} CPUs._", ""]
        with open(args.out + ".tmp", "w") as fh:
            fh.write("\n".join(head + lines) + "\n")
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
