"""`python -m catsac_jax.plot RUN_DIR [RUN_DIR ...]`: learning curves, the diagnostics that show
CAT-SAC at work, and a markdown table of final returns, from run directories that are finished
or still running.

Each curve is one run, or one grid point of a sweep (`sweep.<key>=`), with the mean over its
seeds and a +- std band. Labels are `env/algo` plus the config keys that differ between the
curves. Outputs (in --out, default `<run_dir>/plots` for one run, else `plots/`):
learning_curves.{png,svg}, diagnostics.{png,svg}, summary.md.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import warnings
from dataclasses import dataclass, field

import numpy as np

from catsac_jax import rundir
from catsac_jax.config import (
    AUTO,
    OPERATIONAL,
    Config,
    ConfigError,
    default_of,
    resolve,
    runs_text,
    value_text,
)

# Keys that say where or how a run ran, not what it trained, are never part of a label; a
# sweep's values are, through each curve's grid point.
NOT_IN_LABELS = OPERATIONAL + ("sweep",)
FORMATS = ("png", "svg")


@dataclass
class Curve:
    """One run, or one grid point of a sweep: its rows by seed."""

    run_dir: str
    config: dict
    point: dict  # the swept keys' values of this grid point ({} without a sweep)
    rows: list[dict]
    status: str  # the summary table's: finished, diverged, in progress (or stopped)
    label: str = ""
    seeds: list[int] = field(default_factory=list)

    def series(self, column: str) -> tuple[np.ndarray, np.ndarray]:
        """(steps [T], values [seeds, T]) at the steps every seed has reached; NaN where the
        column is empty (a value that does not apply yet)."""
        by_seed: dict[int, dict[int, float]] = {}
        for row in self.rows:
            value = row.get(column, "")
            by_seed.setdefault(row["seed"], {})[row["step"]] = np.nan if value == "" else float(value)
        steps = sorted(set.intersection(*(set(v) for v in by_seed.values()))) if by_seed else []
        values = np.array([[by_seed[s][t] for t in steps] for s in sorted(by_seed)], float)
        return np.asarray(steps), values.reshape(len(by_seed), len(steps))

    def columns(self, prefix: str) -> list[str]:
        """Columns `prefix<k>` ordered by the integer k (levels -K..K)."""
        names = [c for c in (self.rows[0] if self.rows else {}) if c.startswith(prefix)
                 and c[len(prefix):].lstrip("-").isdigit()]
        return sorted(names, key=lambda c: int(c[len(prefix):]))


# ("auto" keys are left out: a saved config always holds their resolved value.)
_DEFAULTS = {f.name: default_of(f) for f in dataclasses.fields(Config) if default_of(f) != AUTO}


def run_status(run_dir: str) -> str:
    """How the run stands, for the summary table: a stop on non-finite values names the runs
    that had them (the others of the program stopped with them), and so does a run that
    trained on past them (on_divergence=continue)."""
    carried = rundir.carried_on(run_dir)
    past = ("; " + "; ".join(f"{runs_text([name])} diverged at step {info['first_nonfinite_step']}"
                             for name, info in carried.items())
            + f", NaN from then on ({rundir.DIVERGED_FILE})") if carried else ""
    if os.path.exists(os.path.join(run_dir, rundir.SUMMARY_FILE)):
        return "finished" + past
    diverged = rundir.divergence(run_dir)
    if diverged is None:
        return "in progress (or stopped)" + past
    where = f" in {diverged['where']}" if isinstance(diverged.get("where"), str) else ""
    return (f"stopped: non-finite values{where} from step {diverged['first_nonfinite_step']} "
            f"({rundir.DIVERGED_FILE})" + past)


def load(run_dirs: list[str]) -> list[Curve]:
    """The curves of the given run directories; RunDirError for one with no evaluation yet."""
    curves = []
    for run_dir in run_dirs:
        # A run made before a key existed lacks it in config.yaml: it ran with its default.
        config = {**_DEFAULTS, **rundir.read_config(run_dir)}
        rows = rundir.read_metrics(run_dir)
        if not rows:
            raise rundir.RunDirError(f"{run_dir} has no evaluations yet (metrics.csv is empty)")
        status = run_status(run_dir)
        swept = list((config.get("sweep") or {}).keys())
        points: dict[tuple, list[dict]] = {}
        for row in rows:
            points.setdefault(tuple(row[k] for k in swept), []).append(row)
        for values, point_rows in points.items():
            curves.append(Curve(run_dir, config, dict(zip(swept, values, strict=True)), point_rows,
                                status, seeds=sorted({r["seed"] for r in point_rows})))
    _label(curves)
    return curves


# Keys that change nothing in a run without a curiosity model (SAC), or with one global
# temperature: they are no part of such a run's label.
CURIOSITY_KEYS = ("beta", "margin", "curiosity_hidden_size", "curiosity_layers",
                  "curiosity_features", "curiosity_batches", "curiosity_update_every",
                  "curiosity_cache", "curiosity_obs_norm")
LEVEL_KEYS = ("rev", "level_scale")


def _applies(config: dict, key: str) -> bool:
    """Whether `key` changes anything in a run of `config`."""
    if key in CURIOSITY_KEYS:
        return config.get("curiosity", "none") != "none"
    if key in LEVEL_KEYS:
        return config.get("temperature") != "global"
    if key == "bonus_scale":
        return config.get("bonus", "none") != "none"
    return True


def _label(curves: list[Curve]) -> None:
    """`env/algo` + the config keys (and swept values) that differ between the curves, each
    only where it applies (SAC's label names no curiosity-model size)."""
    settings = [{**{k: v for k, v in c.config.items()
                    if k not in NOT_IN_LABELS and not _follows_algo(c.config, k)
                    and _applies(c.config, k)}, **c.point}
                for c in curves]
    keys = sorted({k for s in settings for k in s})
    differing = [k for k in keys if k not in ("env", "algo")  # among the curves it applies to
                 and len({repr(s[k]) for s in settings if k in s}) > 1]
    for curve, setting in zip(curves, settings, strict=True):
        extra = ", ".join(f"{k}={_short(setting[k])}" for k in differing if k in setting)
        curve.label = f"{setting.get('env')}/{setting.get('algo')}" + (f" {extra}" if extra else "")
    names = [c.label for c in curves]
    for curve in curves:  # identical settings (e.g. the same run twice): tell them apart by path
        if names.count(curve.label) > 1:
            curve.label += f" ({os.path.basename(os.path.normpath(curve.run_dir))})"


def _follows_algo(config: dict, key: str) -> bool:
    """True for a key whose value is the one `algo=` (and `bonus=`) picks when left on auto, so
    that `catsac` vs `sac` is not also labelled `temperature=discrete` vs `global`."""
    if key not in ("temperature", "curiosity", "curiosity_cache"):
        return False
    try:
        auto = resolve(Config(algo=config["algo"], bonus=config.get("bonus", "none"),
                              buffer_size=config["buffer_size"], total_steps=config["total_steps"]))
    except (ConfigError, KeyError, TypeError):
        return False
    return getattr(auto, key) == config.get(key)


def _short(value) -> str:
    return value_text(value) if isinstance(value, float) else str(value)


@contextlib.contextmanager
def gaps_are_not_news():
    """Steps where no seed has a value (a level not visited yet) are gaps in a curve, not news:
    numpy's warnings about them are silenced."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Mean of empty slice", RuntimeWarning)
        warnings.filterwarnings("ignore", "Degrees of freedom <= 0", RuntimeWarning)
        yield


def _band(ax, steps, values, label, **style):
    with gaps_are_not_news():
        mean = np.nanmean(values, axis=0) if values.size else values
        std = np.nanstd(values, axis=0) if values.size else values
    (line,) = ax.plot(steps, mean, label=label, **style)
    if values.shape[0] > 1:
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    return line


def _seeds(n: int) -> str:
    return f"{n} seed{'' if n == 1 else 's'}"


def _level_colors(cmap, n: int, middle=None) -> list:
    """One colour per level k = -K..K from a diverging map; `middle` replaces k = 0's (the
    map's middle is a pale grey: fine for an area, too faint for a line)."""
    colors = [cmap(i / max(n - 1, 1)) for i in range(n)]
    if middle is not None:
        colors[n // 2] = middle
    return colors


def _steps_axis(ax) -> None:
    from matplotlib.ticker import EngFormatter

    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 5k, 10k rather than 5000, 10000
    ax.set_xlabel("env steps per seed")


def learning_curves(curves: list[Curve], plt):
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for curve in curves:
        steps, values = curve.series("eval_return")
        _band(ax, steps, values, f"{curve.label} ({_seeds(len(curve.seeds))})")
    _steps_axis(ax)
    ax.set_ylabel("evaluation return (deterministic policy)")
    several = any(len(c.seeds) > 1 for c in curves)
    ax.set_title("learning curves: mean ± std over seeds" if several else "learning curves")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def diagnostics(curves: list[Curve], plt):
    """Per curve: alpha per curiosity level, the fraction of states at each level, and the
    policy's entropy against its target."""
    fig, axes = plt.subplots(len(curves), 3, figsize=(14, 3.3 * len(curves)), squeeze=False)
    for (ax_alpha, ax_levels, ax_entropy), curve in zip(axes, curves, strict=True):
        alphas = curve.columns("alpha_level_")
        cmap = plt.get_cmap("coolwarm")
        for column, color in zip(alphas, _level_colors(cmap, len(alphas), "black"), strict=True):
            steps, values = curve.series(column)
            _band(ax_alpha, steps, values, f"k={column[len('alpha_level_'):]}", color=color)
        ax_alpha.set_yscale("log")
        one_alpha = curve.config.get("temperature") == "global"
        ax_alpha.set_title(f"{curve.label}\n" + ("temperature alpha (one, global)" if one_alpha
                           else "temperature alpha per curiosity level"), fontsize=9)

        levels = curve.columns("level_")
        series = [curve.series(c) for c in levels]
        model = curve.config.get("curiosity", "none") != "none"
        if not model:  # SAC: every state is at level 0 by definition, nothing to show
            ax_levels.text(0.5, 0.5, "no curiosity model (SAC)", transform=ax_levels.transAxes,
                           ha="center", va="center", color="0.5")
            ax_levels.set_xlim(ax_alpha.get_xlim())  # the run's steps, not an empty axis's 0..1
        elif series and series[0][0].size:
            steps = series[0][0]
            with gaps_are_not_news():
                means = np.nan_to_num(np.array([np.nanmean(v, axis=0) for _, v in series]))
            ax_levels.stackplot(steps, means, labels=[f"k={c[len('level_'):]}" for c in levels],
                                colors=_level_colors(cmap, len(levels)))
        ax_levels.set_ylim(0, 1)
        ax_levels.set_title("fraction of update states at each level k" + (
            " (diagnostic model: acts on nothing)" if model and one_alpha else ""), fontsize=9)

        for column, style in (("entropy", "-"), ("target_entropy", "--")):
            steps, values = curve.series(column)
            _band(ax_entropy, steps, values, column.replace("_", " "), ls=style)
        ax_entropy.set_title("policy entropy vs target entropy (mean over states)", fontsize=9)
        for ax in (ax_alpha, ax_levels, ax_entropy):
            _steps_axis(ax)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def summary_table(curves: list[Curve]) -> str:
    """Markdown: the final and the best evaluation return of every curve."""
    lines = ["| curve | run | step | seeds | final eval_return | best mean eval_return (step) | status |",
             "|---|---|---|---|---|---|---|"]
    for curve in curves:
        steps, values = curve.series("eval_return")
        with gaps_are_not_news():  # a step where every seed has diverged
            mean = np.nanmean(values, axis=0)
        best = int(np.nanargmax(mean)) if np.isfinite(mean).any() else 0
        final = values[:, -1][np.isfinite(values[:, -1])]  # a diverged seed's is NaN
        seeds = f"{len(curve.seeds)}" + (f" ({len(final)} finite)" if len(final) < len(curve.seeds) else "")
        final_text = f"{np.mean(final):.2f} ± {np.std(final):.2f}" if len(final) else "nan"
        lines.append(f"| {curve.label} | `{curve.run_dir}` | {steps[-1]} | {seeds} | {final_text} | "
                     f"{mean[best]:.2f} ({steps[best]}) | {curve.status} |")
    return "\n".join(lines) + "\n"


def _save(fig, out: str, name: str, formats) -> list[str]:
    """Each format into a temporary name, then renamed: a reader never sees half a file."""
    written = []
    for fmt in formats:
        path = os.path.join(out, f"{name}.{fmt}")
        tmp = f"{path}.tmp"
        fig.savefig(tmp, format=fmt, dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
        written.append(path)
    return written


def plot(run_dirs: list[str], out: str, formats=FORMATS) -> list[str]:
    """Draw everything for `run_dirs` into `out`; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")  # files only; no display on servers
    import matplotlib.pyplot as plt

    curves = load(run_dirs)
    os.makedirs(out, exist_ok=True)
    written = []
    for name, draw in (("learning_curves", learning_curves), ("diagnostics", diagnostics)):
        fig = draw(curves, plt)
        written += _save(fig, out, name, formats)
        plt.close(fig)
    table = os.path.join(out, "summary.md")
    rundir.write_atomically(table, "# Final returns\n\n" + summary_table(curves))
    return written + [table]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m catsac_jax.plot",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", help="output directory (default: RUN_DIR/plots for one run, "
                        "plots/ for several)")
    parser.add_argument("--format", nargs="+", choices=FORMATS, default=list(FORMATS),
                        dest="formats")
    args = parser.parse_args(argv)
    run_dirs = [rundir.user_path(r) for r in args.run_dirs]
    out = rundir.user_path(args.out) or (os.path.join(run_dirs[0], "plots") if len(run_dirs) == 1
                                         else "plots")
    try:
        if os.path.exists(out) and not os.path.isdir(out):
            raise rundir.RunDirError(f"--out {out} is a file, not a directory")
        rundir.check_writable(out, f"--out {out}")
        try:
            written = plot(run_dirs, out, args.formats)
        except OSError as err:
            raise rundir.cannot_create(f"--out {out}", err) from None
    except rundir.RunDirError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    with open(written[-1]) as fh:
        print(fh.read(), end="")
    print(f"wrote {', '.join(written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
