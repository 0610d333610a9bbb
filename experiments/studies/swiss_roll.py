"""X-RND versus RND on the Swiss Roll maze (paper Sec. 5.2, Fig. 2, 7, 8), with a measured verdict.

Runs `catsac_jax.tools.swiss_roll` for both methods (vmapped over seeds, one jitted program each),
draws the paper's figures and writes the metrics and a plain verdict:

    python experiments/studies/swiss_roll.py                       # about a minute on a 2-core CPU
    python experiments/studies/swiss_roll.py --size 7 --seeds 2 --no-robustness --out /tmp/sr
    python experiments/studies/swiss_roll.py --plot-only           # redraw the figures from the files

Outputs in --out (default experiments/results/swiss_roll/), written to `<out>.incomplete` and
moved into place at the end, so a stopped run never leaves a half-written directory:
fig2a_maze.png, fig2b_rnd.png, fig2c_xrnd.png, fig7_rnd_maps.png, fig8_xrnd_maps.png,
metrics.png, metrics.csv (per visit count), maps.csv (the seeds' mean of min(c, m) of every
cell at every visit count: what Fig. 2b/c, 7 and 8 draw), figures.json (the grid side, margin and
seed count the figures name), summary.md. The figures are always drawn from the written files,
so `--plot-only` draws the same ones again from a committed directory.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from catsac_jax.tools import swiss_roll as sr  # noqa: E402
from experiments import machine, revision  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO / "experiments" / "results" / "swiss_roll"
LABELS = {"rnd": "RND", "xrnd": "X-RND"}
SNAPSHOTS = 12  # maps per method in Fig. 7 / 8
TITLE = "# Swiss Roll maze: X-RND versus RND"
ROBUSTNESS = ({"steps_per_cell": 30}, {"steps_per_cell": 300}, {"size": 11}, {"size": 19},
              {"margin": 0.5})


def experiment(cfg: sr.SwissRollConfig) -> dict:
    """Curiosity [S, L, L] and metrics {name: [S, L]} of both methods."""
    out = {}
    for method in sr.METHODS:
        curiosity = np.asarray(sr.run(cfg, method))
        out[method] = {"curiosity": curiosity, "metrics": sr.metrics(curiosity, cfg.margin)}
    return out


def headline(values: np.ndarray) -> np.ndarray:
    """Average over the visit counts where the metric is defined: one number per seed [S]."""
    return np.nanmean(values, axis=1)


def paired(results: dict, name: str) -> tuple[np.ndarray, str]:
    """Per-seed improvement of X-RND over RND (positive = better) and the verdict word.

    'beats' / 'loses to' when the mean paired difference is beyond two standard errors (a
    two-sided paired test at about 95%), otherwise 'ties with'."""
    sign = 1.0 if sr.HIGHER_IS_BETTER[name] else -1.0
    diff = sign * (headline(results["xrnd"]["metrics"][name])
                   - headline(results["rnd"]["metrics"][name]))
    stderr = np.std(diff, ddof=1) / math.sqrt(diff.size) if diff.size > 1 else np.inf
    if np.mean(diff) > 2 * stderr:
        return diff, "beats"
    if np.mean(diff) < -2 * stderr:
        return diff, "loses to"
    return diff, "ties with"


def mean_std(values: np.ndarray, digits: int = 3) -> str:
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


# ---- figures ----

def maze_image(path: np.ndarray, size: int, values: np.ndarray | None = None) -> np.ndarray:
    """[size, size] float: NaN on walls; on the corridor `values` per cell (or 1)."""
    image = np.full((size, size), np.nan)
    image[path[:, 0], path[:, 1]] = 1.0 if values is None else values
    return image


def draw_maze(path: np.ndarray, size: int, file: Path) -> None:
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    cmap = matplotlib.colors.ListedColormap(["white"])
    cmap.set_bad("0.25")
    ax.imshow(maze_image(path, size), cmap=cmap)
    ax.plot(path[:, 1], path[:, 0], color="0.6", lw=1)
    for cell, color, label in ((path[0], "tab:blue", "start"), (path[-1], "tab:green", "goal")):
        ax.add_patch(plt.Rectangle((cell[1] - 0.5, cell[0] - 0.5), 1, 1, color=color, label=label))
    ax.set_title(f"Swiss Roll maze: {size}x{size} grid, {len(path)} corridor cells")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=2, frameon=False)
    fig.savefig(file, dpi=120, bbox_inches="tight")
    plt.close(fig)


def draw_heatmap(clipped: np.ndarray, margin: float, seeds: int, title: str, file: Path) -> None:
    """Fig. 2b/2c: `clipped` [visit count n, cell i], the seeds' mean of min(c, m), drawn as
    cell index along the path x visited cells."""
    clipped = clipped.T  # [cell i, visit count n]
    cells = clipped.shape[0]
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    im = ax.imshow(clipped, vmin=0.0, vmax=margin, cmap="viridis", aspect="auto",
                   extent=(0.5, cells + 0.5, cells - 0.5, -0.5), interpolation="nearest")
    ax.plot([0.5, cells + 0.5], [-0.5, cells - 0.5], color="white", lw=0.6, ls="--")
    ax.set_xlabel("number of visited cells n")
    ax.set_ylabel("cell index along the path")
    ax.set_title(f"{title}: curiosity clipped to m = {margin:g} (mean of {seeds} seeds)",
                 fontsize=9)
    fig.colorbar(im, ax=ax, label="min(c, m)")
    fig.savefig(file, dpi=120, bbox_inches="tight")
    plt.close(fig)


def snapshot_counts(cells: int) -> list[int]:
    return sorted({int(round(n)) for n in np.linspace(1, cells, SNAPSHOTS)})


def draw_maps(clipped: np.ndarray, path: np.ndarray, size: int, margin: float, title: str,
              file: Path) -> None:
    """Fig. 7/8: the maze coloured by `clipped` (the seeds' mean of min(c, m), [n, i]) at
    several visit counts; dots mark the visited cells, the red one the agent."""
    counts = snapshot_counts(len(path))
    cols = 4
    rows = math.ceil(len(counts) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.7 * rows), squeeze=False)
    cmap = matplotlib.colormaps["viridis"].copy()
    cmap.set_bad("0.25")
    for ax, n in zip(axes.flat, counts, strict=False):
        im = ax.imshow(maze_image(path, size, clipped[n - 1]), vmin=0.0, vmax=margin,
                       cmap=cmap, interpolation="nearest")
        ax.scatter(path[:n, 1], path[:n, 0], s=2, color="white")
        ax.scatter(path[n - 1, 1], path[n - 1, 0], s=12, color="red")
        ax.set_title(f"n = {n}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes.flat[len(counts):]:
        ax.axis("off")
    fig.suptitle(f"{title}: curiosity of every cell, clipped to m = {margin:g}")
    fig.colorbar(im, ax=axes, shrink=0.6, label="min(c, m)")
    fig.savefig(file, dpi=110, bbox_inches="tight")
    plt.close(fig)


def draw_metrics(table: dict, file: Path) -> None:
    """`table`: {method: {metric: (n, mean, std)}} over the n where the metric is defined."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (name, (short, _)) in zip(axes, sr.METRICS.items(), strict=True):
        for method in sr.METHODS:
            n, mean, std = table[method][name]
            ax.plot(n, mean, label=LABELS[method])
            ax.fill_between(n, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("number of visited cells n")
        ax.set_ylabel(short)
        better = "higher" if sr.HIGHER_IS_BETTER[name] else "lower"
        ax.set_title(f"{short} ({better} is better)", fontsize=9)
        ax.legend()
    fig.savefig(file, dpi=110, bbox_inches="tight")
    plt.close(fig)


FIGURE_FILES = ("metrics.csv", "maps.csv", "figures.json")  # what the figures are drawn from


def write_figure_inputs(results: dict, cfg: sr.SwissRollConfig, out: Path) -> None:
    write_csv(results, out / "metrics.csv")
    with (out / "maps.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        cells = results["rnd"]["curiosity"].shape[-1]
        writer.writerow(["method", "n"] + [f"cell_{i}" for i in range(1, cells + 1)])
        for method in sr.METHODS:
            clipped = np.minimum(results[method]["curiosity"], cfg.margin).mean(axis=0)
            for n, row in enumerate(clipped, start=1):
                writer.writerow([method, n] + [f"{v:.6g}" for v in row])
    (out / "figures.json").write_text(json.dumps(
        {"size": cfg.size, "margin": cfg.margin, "seeds": cfg.seeds}, indent=2) + "\n")


def draw_figures(out: Path) -> list[str]:
    """Every figure of `out` from its FIGURE_FILES; the names drawn."""
    spec = json.loads((out / "figures.json").read_text())
    size, margin, seeds = spec["size"], spec["margin"], spec["seeds"]
    maps = {m: [] for m in sr.METHODS}
    with (out / "maps.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            maps[row["method"]].append([float(v) for k, v in row.items() if k.startswith("cell_")])
    table = {m: {} for m in sr.METHODS}
    with (out / "metrics.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    for method in sr.METHODS:
        for name in sr.METRICS:
            defined = [r for r in rows if r["method"] == method and r[f"{name}_mean"] != ""]
            table[method][name] = tuple(np.array([float(r[k]) for r in defined]) for k in
                                        ("n", f"{name}_mean", f"{name}_std"))
    path = sr.spiral_path(size)
    drawn = ["fig2a_maze.png"]
    draw_maze(path, size, out / drawn[0])
    for method, fig in (("rnd", "fig2b"), ("xrnd", "fig2c")):
        drawn.append(f"{fig}_{method}.png")
        draw_heatmap(np.array(maps[method]), margin, seeds, LABELS[method], out / drawn[-1])
    for method, fig in (("rnd", "fig7"), ("xrnd", "fig8")):
        drawn.append(f"{fig}_{method}_maps.png")
        draw_maps(np.array(maps[method]), path, size, margin, LABELS[method], out / drawn[-1])
    drawn.append("metrics.png")
    draw_metrics(table, out / drawn[-1])
    return drawn


# ---- tables ----

def write_csv(results: dict, file: Path) -> None:
    with file.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "n"] + [f"{k}_{s}" for k in sr.METRICS for s in ("mean", "std")])
        for method in sr.METHODS:
            per_n = results[method]["metrics"]
            for i in range(next(iter(per_n.values())).shape[1]):
                row = [method, i + 1]
                for name in sr.METRICS:
                    column = per_n[name][:, i]
                    row += ["", ""] if np.all(np.isnan(column)) else \
                        [f"{np.mean(column):.6g}", f"{np.std(column):.6g}"]
                writer.writerow(row)


def summary(cfg, results, robustness, command, seconds, code) -> str:
    cells = results["rnd"]["curiosity"].shape[-1]
    verdicts = {name: paired(results, name) for name in sr.METRICS}
    wins = [sr.METRICS[name][0] for name, (_, word) in verdicts.items() if word == "beats"]
    losses = [sr.METRICS[name][0] for name, (_, word) in verdicts.items() if word == "loses to"]
    lines = [
        TITLE + " (paper Sec. 5.2, Fig. 2, 7, 8)",
        "",
        f"Command: `{command}`  ",
        f"Commit {code}, {datetime.date.today()}, {machine.cpu_kind()} "
        f"with {os.cpu_count()} CPU cores; whole run {seconds:.0f} s (compilation included).",
        "",
        f"Setup: {cfg.size}x{cfg.size} grid, one spiral corridor of {cells} cells from the outer "
        f"corner to the centre, features (x, y) in [-1, 1]^2. After each new cell: "
        f"{cfg.steps_per_cell} Adam steps (lr {cfg.lr:g}) on minibatches of {cfg.batch_size} "
        f"visited positions; networks {cfg.hidden_layers}x{cfg.hidden_size} hidden, "
        f"{cfg.features} features; X-RND beta {cfg.beta:g}, margin m {cfg.margin:g}. "
        f"{cfg.seeds} seeds (key {cfg.seed}); seed s gives both methods the same initial "
        "networks and minibatches.",
        "",
        "## Verdict",
        "",
    ]
    if len(wins) == len(sr.METRICS):
        lines.append("**X-RND beats RND on all three metrics in this reproduction.**")
    elif not wins:
        lines.append("**X-RND does not beat RND on any metric in this reproduction.**")
    else:
        lines.append(f"**X-RND beats RND on {', '.join(wins)}"
                     + (f"; it loses on {', '.join(losses)}" if losses else "")
                     + " in this reproduction.**")
    lines += ["", "Metrics (per number of visited cells n, then averaged over n):", ""]
    lines += [f"- {short}: {description}." for short, description in sr.METRICS.values()]
    lines += [
        "",
        "'Beats' means the mean per-seed (paired) improvement exceeds two standard errors.",
        "",
        f"## Headline: each metric averaged over n, mean ± std over {cfg.seeds} seeds",
        "",
        "| metric | RND | X-RND | X-RND improvement (paired) | seeds where X-RND is better | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for name, (short, _) in sr.METRICS.items():
        diff, word = verdicts[name]
        lines.append(
            f"| {short} | {mean_std(headline(results['rnd']['metrics'][name]))} | "
            f"{mean_std(headline(results['xrnd']['metrics'][name]))} | {mean_std(diff)} | "
            f"{int(np.sum(diff > 0))}/{diff.size} | X-RND {word} RND |")
    lines += [
        "",
        "AUC is undefined once every cell is visited (n = L); the far fraction needs a cell "
        f"{sr.FAR_AHEAD} ahead of the agent (n <= L - {sr.FAR_AHEAD}). Averages skip those n.",
        "",
        "## Per visit count (mean ± std over seeds; every n in metrics.csv)",
        "",
        "| n | " + " | ".join(f"{LABELS[m]} {short}" for short, _ in sr.METRICS.values()
                             for m in sr.METHODS) + " |",
        "|---|" + "---|" * (2 * len(sr.METRICS)),
    ]
    for n in snapshot_counts(cells):
        row = [str(n)]
        for name in sr.METRICS:
            for method in sr.METHODS:
                column = results[method]["metrics"][name][:, n - 1]
                row.append("—" if np.all(np.isnan(column)) else mean_std(column))
        lines.append("| " + " | ".join(row) + " |")
    if robustness:
        lines += [
            "",
            "## Robustness: one setting changed at a time (headline metrics, mean over seeds)",
            "",
            "| change | cells | " + " | ".join(f"{LABELS[m]} {short}" for short, _ in sr.METRICS.values()
                                              for m in sr.METHODS) + " | X-RND beats RND on |",
            "|---|---|" + "---|" * (2 * len(sr.METRICS) + 1),
        ]
        for change, res in robustness:
            row = [", ".join(f"{k}={v}" for k, v in change.items()),
                   str(res["rnd"]["curiosity"].shape[-1])]
            for name in sr.METRICS:
                for method in sr.METHODS:
                    row.append(f"{np.mean(headline(res[method]['metrics'][name])):.3f}")
            won = [short for name, (short, _) in sr.METRICS.items() if paired(res, name)[1] == "beats"]
            row.append(", ".join(won) or "none")
            lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        "## Figures",
        "",
        "- `fig2a_maze.png`: the maze (start blue, goal green).",
        "- `fig2b_rnd.png`, `fig2c_xrnd.png`: min(c, m), cell index along the path (y) x number "
        "of visited cells (x); ideal: ~0 above the dashed diagonal (visited), ~m below it.",
        "- `fig7_rnd_maps.png`, `fig8_xrnd_maps.png`: the maze coloured by min(c, m) at "
        f"{len(snapshot_counts(cells))} visit counts.",
        "- `metrics.png`: the three metrics against n (mean ± std over seeds).",
        "",
        "Each is drawn from `metrics.csv`, `maps.csv` (the seeds' mean of min(c, m) of every cell "
        "at every n) and `figures.json`: `python experiments/studies/swiss_roll.py --plot-only --out "
        "<this directory>` draws them again.",
        "",
    ]
    return "\n".join(lines)


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _is_result(directory: Path) -> bool:
    """A directory this script wrote (and may replace): its summary.md has our title."""
    summary = directory / "summary.md"
    return summary.is_file() and summary.read_text().startswith(TITLE)


def fail(message: str) -> None:
    """Bad input: one line and exit status 2, as argparse and the training CLI do."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = sr.SwissRollConfig()
    parser.add_argument("--size", type=int, default=defaults.size, help="odd grid side >= 5")
    parser.add_argument("--seeds", type=positive_int, default=defaults.seeds)
    parser.add_argument("--steps-per-cell", type=positive_int, default=defaults.steps_per_cell)
    parser.add_argument("--beta", type=float, default=defaults.beta)
    parser.add_argument("--margin", type=float, default=defaults.margin)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--robustness", action=argparse.BooleanOptionalAction, default=True,
                        help="also rerun with one setting changed at a time (default: on)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--plot-only", action="store_true",
                        help="redraw the figures of --out from its metrics.csv, maps.csv and "
                        "figures.json (no training)")
    args = parser.parse_args()
    if args.plot_only:
        out = args.out.resolve()
        missing = [name for name in FIGURE_FILES if not (out / name).is_file()]
        if missing:
            fail(f"{out} has no {', '.join(missing)}: not a Swiss Roll result with its figures' "
                 "data (run without --plot-only to make one)")
        drawn = draw_figures(out)
        print(f"redrew {len(drawn)} figures in {out}: {', '.join(drawn)}")
        return
    try:
        cfg = sr.SwissRollConfig(size=args.size, seeds=args.seeds, steps_per_cell=args.steps_per_cell,
                                 beta=args.beta, margin=args.margin, seed=args.seed)
        robustness_cfgs = [(change, cfg.replace(**change)) for change in ROBUSTNESS] \
            if args.robustness else []
    except ValueError as e:
        fail(str(e))
    out = args.out.resolve()
    if out.exists() and not _is_result(out):
        fail(f"{out} exists and is not a Swiss Roll result directory; choose another --out")

    start, code = time.perf_counter(), revision.stamp()  # the code, before it runs
    results = experiment(cfg)
    robustness = [(change, experiment(c)) for change, c in robustness_cfgs]
    seconds = time.perf_counter() - start

    staging = out.with_name(out.name + ".incomplete")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    write_figure_inputs(results, cfg, staging)
    draw_figures(staging)
    command = "python experiments/studies/swiss_roll.py " + " ".join(sys.argv[1:])
    text = summary(cfg, results, robustness, command.strip(), seconds, code)
    (staging / "summary.md").write_text(text)
    if out.exists():  # a previous result of this script (checked above): replaced whole
        shutil.rmtree(out)
    staging.rename(out)
    print(text.split("## Per visit count")[0].rstrip())
    print(f"\nwrote {out} ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
