"""The example curves of docs/tools.md, SAC beside CAT-SAC, trained and drawn into experiments/results/:
`--preset pendulum` (default): inverted_pendulum, 2 seeds, 20K steps each (make curves, a few
minutes on 2 cores) into curves/; `--preset dmc-cheetah`: MuJoCo Playground's dmc/CheetahRun,
2 seeds, 100K steps each (25-35 min per algorithm here) into dmc_curves/.

The runs train in `--work` (default runs/curves/<preset>/<algo>); one stopped by Ctrl-C or
SIGTERM resumes from its checkpoint when the command is given again, and a finished one is not
trained again. Once every algorithm has finished, their config.yaml, metrics.csv and
summary.json (not their checkpoints) are copied into <out>/runs/<algo>/, and the figures and
summary.md are drawn from those copies, so `--plot-only` redraws them without training.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
from dataclasses import dataclass, field

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)
RESULTS = os.path.join(REPO, "experiments", "results")
ALGOS = ("catsac", "sac")
KEPT = ("config.yaml", "metrics.csv", "summary.json")


@dataclass(frozen=True)
class Preset:
    out: str  # under experiments/results/
    keys: dict = field(default_factory=dict)  # Config keys shared by every algorithm


PRESETS = {
    "pendulum": Preset("curves", dict(env="inverted_pendulum", seeds=2, total_steps=20_000,
                                      learning_starts=1000)),
    # Evaluating every 2500 steps keeps ten 1000-step evaluation episodes at a few percent of
    # the run; a buffer as long as the run never wraps, so it equals the default 1e6 buffer.
    "dmc-cheetah": Preset("dmc_curves", dict(env="dmc/CheetahRun", seeds=2, total_steps=100_000,
                                             eval_every=2500, buffer_size=100_000)),
}


def _finished(run_dir: str, keys: dict) -> bool:
    """Whether `run_dir` is a finished run of `keys`; ConfigError (one line) if it is a finished
    run of other keys (an unfinished one is checked by the resume itself)."""
    path = os.path.join(run_dir, "summary.json")
    if not os.path.isfile(path):
        return False
    from catsac_jax import rundir
    from catsac_jax.config import ConfigError

    saved = rundir.load_config(os.path.join(run_dir, rundir.CONFIG_FILE))
    for key, value in keys.items():  # total_steps may grow: the run then resumes
        if key not in ("run_dir", "total_steps") and getattr(saved, key) != value:
            raise ConfigError(f"{run_dir} is a finished run with {key}={getattr(saved, key)}, not "
                              f"{key}={value}: give another --work")
    with open(path) as fh:
        step = json.load(fh)["step"]
    if step > keys["total_steps"]:
        raise ConfigError(f"{run_dir} is a finished run of {step} steps, not "
                          f"total_steps={keys['total_steps']}: give another --work")
    return step == keys["total_steps"]


def train(preset: Preset, work: str, out: str) -> None:
    from catsac_jax import enable_compilation_cache
    from catsac_jax import train as trainer
    from catsac_jax.config import Config

    enable_compilation_cache()
    for algo in ALGOS:
        run_dir = os.path.join(work, algo)
        keys = dict(preset.keys, algo=algo, run_dir=run_dir)
        if _finished(run_dir, keys):
            print(f"{run_dir}: finished, not trained again")
            continue
        if os.path.exists(os.path.join(run_dir, "config.yaml")):
            # Every preset key is given, so a resume refuses a directory made with other values.
            keys["resume"] = run_dir
        trainer.run(Config(**keys), given=set(keys))
    for algo in ALGOS:  # only once all have finished: the kept runs stay one set
        kept = os.path.join(out, "runs", algo)
        shutil.rmtree(kept, ignore_errors=True)
        os.makedirs(kept)
        for name in KEPT:
            shutil.copy2(os.path.join(work, algo, name), kept)


def draw(out: str) -> list[str]:
    from catsac_jax import plot

    with contextlib.chdir(out):  # the tables name the runs by their paths: keep them relative
        return [os.path.normpath(os.path.join(out, p)) for p in
                plot.plot([os.path.join("runs", a) for a in ALGOS], ".", formats=("png",))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="pendulum")
    parser.add_argument("--plot-only", action="store_true", help="redraw from the kept runs")
    parser.add_argument("--out", help="default: experiments/results/<the preset's folder>")
    parser.add_argument("--work", help="where the runs train (default: runs/curves/<preset>)")
    args = parser.parse_args(argv)
    preset = PRESETS[args.preset]
    out = args.out or os.path.join(RESULTS, preset.out)
    if not args.plot_only:
        from catsac_jax.config import ConfigError
        from catsac_jax.host.stops import RunStopped

        work = args.work or os.path.join(REPO, "runs", "curves", args.preset)
        try:
            train(preset, work, out)
        except ConfigError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except RunStopped as err:  # Ctrl-C / SIGTERM: the kept runs and figures are unchanged
            print(f"stopped: {err}; give the same command to continue; the kept runs and "
                  "figures are unchanged", file=sys.stderr)
            return err.exit_code
    for path in draw(out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
