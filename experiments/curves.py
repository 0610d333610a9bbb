"""The README's example curves: SAC and CAT-SAC on inverted_pendulum (2 seeds, 20K steps each),
trained and drawn into experiments/results/curves/ (make curves, a few minutes on 2 cores).

The runs' config.yaml, metrics.csv and summary.json are kept in curves/runs/<algo>/ (not their
checkpoints), and the figures and summary.md are drawn from those copies, so `--plot-only`
redraws them without training.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
OUT = os.path.join(REPO, "experiments", "results", "curves")
KEYS = dict(env="inverted_pendulum", seeds=2, total_steps=20_000, learning_starts=1000)
ALGOS = ("catsac", "sac")
KEPT = ("config.yaml", "metrics.csv", "summary.json")


def train(out: str) -> None:
    from catsac_jax import enable_compilation_cache
    from catsac_jax import train as trainer
    from catsac_jax.config import Config

    enable_compilation_cache()
    with tempfile.TemporaryDirectory() as tmp:
        for algo in ALGOS:
            trainer.run(Config(**KEYS, algo=algo, run_dir=os.path.join(tmp, algo)))
        for algo in ALGOS:  # only once both have finished: the kept runs stay one set
            kept = os.path.join(out, "runs", algo)
            shutil.rmtree(kept, ignore_errors=True)
            os.makedirs(kept)
            for name in KEPT:
                shutil.copy2(os.path.join(tmp, algo, name), kept)


def draw(out: str) -> list[str]:
    from catsac_jax import plot

    with contextlib.chdir(out):  # the tables name the runs by their paths: keep them relative
        return [os.path.join(out, p) for p in
                plot.plot([os.path.join("runs", a) for a in ALGOS], ".", formats=("png",))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plot-only", action="store_true", help="redraw from the kept runs")
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args(argv)
    if not args.plot_only:
        from catsac_jax.stops import RunStopped

        try:
            train(args.out)
        except RunStopped as err:  # Ctrl-C / SIGTERM: nothing kept changed
            print(f"stopped: {err}; the kept runs and figures are unchanged", file=sys.stderr)
            return err.exit_code
    for path in draw(args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
