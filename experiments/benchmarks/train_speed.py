"""Measured speed of real training runs: env-steps/s after compilation, and compile time.

Runs `catsac_jax.train.run` for each (algo, seeds) given, with the paper's settings on
`env` except a short budget, and reports per-seed env-steps/s as the median over the chunks
that are entirely past `learning_starts` (so every step does one gradient update), the
aggregate over seeds, and the compile time.

    python experiments/benchmarks/train_speed.py --env ant --algos sac catsac --seeds 1 4 --total-steps 8000
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile

from catsac_jax import enable_compilation_cache, train
from catsac_jax.config import Config
from catsac_jax.host import cli


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="ant")
    parser.add_argument("--algos", nargs="+", default=["sac", "catsac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 4])
    parser.add_argument("--total-steps", type=int, default=8000)
    parser.add_argument("--learning-starts", type=int, default=5000)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="more config keys, as on the training command line")
    args = parser.parse_args()
    extra, given = cli.parse_args(args.set)
    extra = {k: getattr(extra, k) for k in given}
    enable_compilation_cache()
    print(f"extra keys: {' '.join(args.set) or '(none)'}")
    print("| env | algo | seeds | env-steps/s per seed | aggregate | compile s |")
    print("|---|---|---|---|---|---|")
    for algo in args.algos:
        for seeds in args.seeds:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = dataclasses.replace(
                    Config(**{**extra, "env": args.env, "algo": algo, "seeds": seeds,
                              "total_steps": args.total_steps,
                              "learning_starts": args.learning_starts}),
                    run_dir=f"{tmp}/run", checkpoint_every=args.total_steps)
                result = train.run(cfg, progress=False)
            steady = [float(r["env_steps_per_s"]) for r in result.rows
                      if int(r["seed"]) == cfg.seed
                      and int(r["step"]) - cfg.eval_every >= args.learning_starts]
            sps = statistics.median(steady)
            print(f"| {args.env} | {algo} | {seeds} | {sps:.0f} | {sps * seeds:.0f} | "
                  f"{result.compile_s:.1f} |", flush=True)


if __name__ == "__main__":
    main()
