"""What every campaign's report is made of: a suite's Table 1 (its cells, CAT-SAC minus SAC
seed by seed, each program's cost, CAT-SAC's whole-run cost), its learning curves and
diagnostics, and the statistics and file helpers the reports share, all from the copied CSVs
alone (no training). The reports: mujoco_report.py (Brax/MJX, with the baseline check and
the bf16 check), gym_report.py (Gymnasium), ablations_report.py and pooled_report.py.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np

from experiments.campaigns import (
    campaign,
    mujoco_campaign,  # Table 1's protocol (algorithms, seeds, steps), which every suite follows
)

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from catsac_jax import plot, rundir  # noqa: E402
from catsac_jax.config import Config  # noqa: E402

LAST = 10  # "the mean over the last 10 evaluations"
EVAL_EVERY = Config().eval_every  # every run of both campaigns, and Brax's as we ran it
RANDOM_STEPS = Config().learning_starts  # uniform random actions, no updates
# The paper's Table 1 (Gym's MuJoCo tasks, v2-era, 6 runs, 200K steps): mean, std.
PAPER = {"halfcheetah": {"sac": (5470.9, 600.8), "catsac": (6159.7, 865.6)},
         "walker2d": {"sac": (1419.3, 364.8), "catsac": (2666.2, 633.0)},
         "hopper": {"sac": (1341.2, 694.9), "catsac": (3011.1, 274.1)},
         "ant": {"sac": (1055.3, 292.5), "catsac": (2444.8, 856.3)}}
ALGO_NAMES = {"sac": "SAC", "catsac": "CAT-SAC", "brax": "Brax SAC"}


@dataclass(frozen=True)
class Suite:
    """One benchmark's Table 1: its envs (in table order), the programs of a cell, and the
    paper's row for each env."""

    name: str  # in titles: "Brax/MJX"
    envs: tuple[str, ...]
    runs: Callable[[str, str], list]  # (env, algo) -> the cell's programs
    paper_env: Callable[[str], str]  # env -> its key in PAPER
    panel: Callable[[str], str]  # env -> its figure panel's title
    heading: str  # Table 1's first paragraph after the title


def series(rows: list[dict], column: str = "eval_return", seeds=None, last_step=None):
    """(steps [T], values [seeds, T]) at the steps every chosen seed has reached."""
    by_seed: dict[int, dict[int, float]] = {}
    for row in rows:
        if (seeds is None or row["seed"] in seeds) and (last_step is None or row["step"] <= last_step):
            value = row.get(column, "")
            by_seed.setdefault(row["seed"], {})[row["step"]] = math.nan if value == "" else float(value)
    if not by_seed:
        return np.zeros(0, int), np.zeros((0, 0))
    steps = sorted(set.intersection(*(set(v) for v in by_seed.values())))
    return np.asarray(steps), np.array([[by_seed[s][t] for t in steps] for s in sorted(by_seed)])


def welch_p(a, b) -> float:
    """Two-sided Welch t-test p-value; NaN with fewer than two values on a side."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return math.nan
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def p_text(p: float) -> str:
    """A p-value for a table: "n/a" where it is undefined (too few seeds, or both sides
    without spread, as when every seed of a sparse task scores 0)."""
    return "n/a" if math.isnan(p) else f"{p:.3f}"


# Every "mean ± std" here (np.std's default, as in the figures' shading).
STD_NOTE = ("std: the seeds' population standard deviation (ddof = 0; the n - 1 estimate is "
            "1.15x as large for 4 seeds, 1.22x for 3).")


def relative(new: float, old: float) -> str:
    return f"{(new - old) / abs(old):+.0%}" if old else "n/a"


def mean_std(values) -> str:
    values = np.asarray(values, float)
    return f"{values.mean():.1f} ± {values.std():.1f}" if values.size else "—"


def load(results: str, run) -> tuple[list[dict], dict, dict] | None:
    """A run's (rows, summary, campaign record) from the results, or None if not there."""
    out = campaign.results_dir(results, run)
    if not os.path.exists(os.path.join(out, "metrics.csv")):
        return None
    rows = rundir.read_metrics(out)
    summary = campaign._read_json(os.path.join(out, "summary.json")) or {}
    record = campaign._read_json(os.path.join(out, campaign.CAMPAIGN_FILE)) or {}
    return rows, summary, record


def cell_rows(results: str, env: str, algo: str, suite: Suite) -> list[dict]:
    """The rows of every seed of a Table 1 cell, from all its programs' results."""
    rows = []
    for run in suite.runs(env, algo):
        loaded = load(results, run)
        rows += loaded[0] if loaded else []
    return rows


def final_stats(rows, step: int, seeds=None, what: str = "the run"):
    """Per seed: the return of the evaluation at `step`, and the mean of the last LAST
    evaluations up to it; None if some seed has not reached `step` (or no rows)."""
    steps, values = series(rows, seeds=seeds, last_step=step)
    if not steps.size or steps[-1] != step:
        return None
    return values[:, -1], last_mean(steps, values, what)


def last_mean(steps, values, what: str):
    """Each seed's mean over the last LAST evaluations, which must be every EVAL_EVERY steps
    up to the last (what the tables say they are): ValueError if one is missing."""
    want = list(range(int(steps[-1]) - (LAST - 1) * EVAL_EVERY, int(steps[-1]) + 1, EVAL_EVERY))
    if [int(s) for s in steps[-LAST:]] != want:
        raise ValueError(f"{what}: the last {LAST} evaluations up to step {int(steps[-1])} are "
                         f"not every {EVAL_EVERY} steps: {[int(s) for s in steps[-LAST:]]}")
    return values[:, -LAST:].mean(axis=1)


def chunks(rows) -> list[tuple[int, int, float]]:
    """(first step, last step, seconds) of each training chunk of one seed (compilation and
    evaluations left out): each evaluation's step gap over the env-steps/s of its chunk."""
    mine = sorted((r["step"], r["env_steps_per_s"]) for r in rows
                  if r["seed"] == rows[0]["seed"] and r["env_steps_per_s"] != "")
    starts = [0] + [step for step, _ in mine[:-1]]
    return [(a, b, (b - a) / sps) for a, (b, sps) in zip(starts, mine, strict=True)]


def cpu_models(record: dict) -> str:
    """The processors of a program's segments (their kind where recorded, else the model name),
    each once, in the order they ran."""
    models = [seg.get("machine", {}).get("cpu_kind") or seg.get("machine", {}).get("cpu", "?")
              for seg in record.get("segments", [])]
    return ", ".join(dict.fromkeys(models)) or "?"


def run_cost(rows, record, seeds: int) -> tuple[float, float]:
    """(whole-run wall hours over all segments, mean env-steps/s of the program: the env steps
    of the training chunks past the random phase over their time, times the seeds)."""
    learning = [(b - a, t) for a, b, t in chunks(rows) if a >= RANDOM_STEPS]
    rate = sum(n for n, _ in learning) / sum(t for _, t in learning) * seeds if learning else math.nan
    return record.get("wall_s", math.nan) / 3600, rate


def training_seconds(rows) -> float:
    """Seconds the training chunks of one seed took (compilation and evaluations left out)."""
    return float(sum(t for _, _, t in chunks(rows)))


def overhead_section(results: str, suite: Suite) -> list[str]:
    """CAT-SAC's whole-run cost over SAC's on the same seeds (issue 15's target: <= 15%), per
    env whose Table 1 programs have all finished."""
    lines = ["", "## CAT-SAC's whole-run cost over SAC (same seeds, same programs)", "",
             "Sums over the env's two programs per algo. Wall: the runner's time over all "
             "segments (compilation, evaluations and restarts included). Chunks: the training "
             "chunks alone (each evaluation's step gap over its chunk's env-steps/s). Runs made "
             "hours apart on a noisy machine: a rough figure, not a side-by-side timing. An env "
             "whose SAC and CAT-SAC programs of the same seeds ran on different CPU kinds gets "
             "no overhead: the kinds differ in speed by more than CAT-SAC's cost.", "",
             "| env | SAC wall (h) | CAT-SAC wall (h) | overhead | SAC chunks (h) | "
             "CAT-SAC chunks (h) | overhead |", "|---|---|---|---|---|---|---|"]
    reported = 0
    for env in suite.envs:
        totals, cpus = {}, {}
        for algo in mujoco_campaign.ALGOS:
            loaded = [load(results, run) for run in suite.runs(env, algo)]
            if not all(loaded) or any(summary.get("step", 0) < run.total_steps for run, (_, summary, _)
                                      in zip(suite.runs(env, algo), loaded, strict=True)):
                break
            totals[algo] = (sum(record.get("wall_s", math.nan) for _, _, record in loaded) / 3600,
                            sum(training_seconds(rows) for rows, _, _ in loaded) / 3600)
            cpus[algo] = [cpu_models(record) for _, _, record in loaded]
        if len(totals) < len(mujoco_campaign.ALGOS):
            continue
        (sac_wall, sac_chunks), (cat_wall, cat_chunks) = totals["sac"], totals["catsac"]
        # Program by program: seed half s of both algorithms on the same CPU kind(s).
        if cpus["sac"] == cpus["catsac"]:
            wall, chunk = f"{cat_wall / sac_wall - 1:+.1%}", f"{cat_chunks / sac_chunks - 1:+.1%}"
        else:
            wall = chunk = "CPU kinds differ"
        lines.append(f"| {env} | {sac_wall:.2f} | {cat_wall:.2f} | {wall} | "
                     f"{sac_chunks:.2f} | {cat_chunks:.2f} | {chunk} |")
        reported += 1
    if not reported:
        lines.append("| (no env has all its programs finished yet) | | | | | | |")
    return lines


def second_half(rows, column: str, half: int) -> np.ndarray:
    """Each seed's mean of `column` over the chunks after step `half` (NaN chunks left out)."""
    steps, values = series(rows, column)
    with plot.gaps_are_not_news():
        return np.nanmean(values[:, steps > half], axis=1)


def episode_lengths(rows, half: int) -> np.ndarray:
    """Each seed's mean training-episode length after step `half`: its env steps there over
    the episodes that ended there."""
    steps, episodes = series(rows, "episodes")
    after = steps > half
    ended = np.nansum(episodes[:, after], axis=1)
    return np.where(ended > 0, (steps[after][-1] - half) / np.maximum(ended, 1), math.nan)


def diagnostics_section(results: str, suite: Suite) -> list[str]:
    """Where CAT-SAC's update states fall, and its entropy, temperature and training episodes
    beside SAC's, over the second half of the runs, per env with both cells complete."""
    half = mujoco_campaign.STEPS // 2
    lines = ["", f"## CAT-SAC's diagnostics beside SAC's ({half // 1000}K-"
             f"{mujoco_campaign.STEPS // 1000}K env steps)", "",
             f"Means over the training chunks after step {half // 1000}K, then over the "
             f"{mujoco_campaign.SEEDS} seeds. k: the "
             "share of CAT-SAC's update states (the sampled batches) at each curiosity level; "
             "their target entropy is SAC's -|A| plus k. Target entropy and entropy: the mean "
             "h(s) and the policy's entropy estimate -log pi over the update states; alpha: the "
             "mean temperature over them (CAT-SAC: each state's level's); episode: the training "
             "episodes' mean length in env steps (env steps over the episodes that ended), the "
             "seeds' range in brackets. CAT-SAC / SAC in each pair; — where a run did not "
             "record it or no episode ended.", "",
             "| env | k ≤ -2 | k = -1 | k = 0 | k = +1 | k ≥ +2 | target entropy | entropy | "
             "alpha | training episode (steps) |", "|---|---|---|---|---|---|---|---|---|---|"]
    reported = 0
    for env in suite.envs:
        rows = {algo: cell_rows(results, env, algo, suite) for algo in mujoco_campaign.ALGOS}
        if any(isinstance(cell_text(r, mujoco_campaign.STEPS, f"{env} {algo}"), str)
               for algo, r in rows.items()):
            continue
        cat, sac = rows["catsac"], rows["sac"]
        share = {}
        for column in sorted({c for r in cat for c in r if c.startswith("level_")}):
            share[int(column[len("level_"):])] = second_half(cat, column, half).mean()
        bins = [sum(v for k, v in share.items() if k <= -2), share.get(-1, 0.0), share.get(0, 0.0),
                share.get(1, 0.0), sum(v for k, v in share.items() if k >= 2)]
        cells = [env] + [f"{100 * b:.1f}%" for b in bins]
        for column, digits in (("target_entropy", 2), ("entropy", 2), ("alpha_mean", 3)):
            pair = [second_half(r, column, half).mean() for r in (cat, sac)]
            cells.append(" / ".join(f"{v:.{digits}f}" if np.isfinite(v) else "—" for v in pair))
        lengths = [episode_lengths(r, half) for r in (cat, sac)]
        cells.append(" / ".join(f"{v.mean():.0f} ({v.min():.0f}-{v.max():.0f})"
                                if np.isfinite(v).all() else "—" for v in lengths))
        lines.append("| " + " | ".join(cells) + " |")
        reported += 1
    if not reported:
        lines.append("| (no env has both cells complete yet) | | | | | | | | | |")
    return lines


def paired_t_p(a, b) -> float:
    """Two-sided paired t-test p-value of a against b (same seeds, same order)."""
    from scipy import stats

    return float(stats.ttest_rel(a, b).pvalue) if len(a) >= 2 else math.nan


def welch_interval(a, b, level: float = 0.95) -> tuple[float, float]:
    """The Welch confidence interval of mean(a) - mean(b): the n - 1 variances, and the
    Welch-Satterthwaite degrees of freedom."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    half = stats.t.ppf((1 + level) / 2, dof) * math.sqrt(va + vb)
    diff = a.mean() - b.mean()
    return diff - half, diff + half


def paired_section(cells_by_env: dict[str, dict]) -> list[str]:
    """CAT-SAC minus SAC seed by seed (seed s of both shares initial networks and random-phase
    data), per env whose two cells are complete."""
    lines = ["", "## CAT-SAC minus SAC, seed by seed", "",
             "Seed s of both algorithms starts from the same networks and random-phase data, so "
             "the seeds pair up. Differences in seed order (0-3); p: two-sided paired t-test; "
             "interval: the Welch 95% confidence interval of the difference of the cells' means "
             "(unpaired, as the table's p).", "",
             "| env | @200K, per seed | paired p | last 10, per seed | paired p | "
             "last 10: Welch 95% interval |", "|---|---|---|---|---|---|"]
    reported = 0
    for env, cells in cells_by_env.items():
        sac, cat = cells["sac"], cells["catsac"]
        if isinstance(sac, str) or isinstance(cat, str):
            continue
        row = [env]
        for i in (0, 1):  # final, last-10 mean
            diff = cat[i] - sac[i]
            row += [", ".join(f"{d:+.0f}" for d in diff), f"{paired_t_p(cat[i], sac[i]):.3f}"]
        low, high = welch_interval(cat[1], sac[1])
        row.append(f"{low:+.0f} to {high:+.0f}")
        lines.append("| " + " | ".join(row) + " |")
        reported += 1
    if not reported:
        lines.append("| (no env has both cells complete yet) | | | | | |")
    return lines


def cell_text(rows: list[dict], step: int, what: str):
    """A cell's per-seed (final, last-10 mean), or a short status text."""
    if not rows:
        return "not run yet"
    stats = final_stats(rows, step, what=what)
    seeds = {r["seed"] for r in rows}
    if stats is None or len(seeds) < mujoco_campaign.SEEDS:
        reached = min(max(r["step"] for r in rows if r["seed"] == s) for s in seeds)
        return f"{len(seeds)} seeds, at {reached // 1000}K"
    return stats


def table1(results: str, suite: Suite) -> str:
    lines = [
        f"# Table 1 on {suite.name}: final evaluation return at 200K env steps",
        "",
        "Mean ± std over seeds 0-3 (4 seeds) of the deterministic-policy return (10 episodes) "
        "at step 200K, and of each seed's mean over the last 10 evaluations (191K-200K). "
        "Δ: CAT-SAC's relative change over SAC; p: two-sided Welch t-test over the seeds. "
        + STD_NOTE + " " + suite.heading,
        "",
        "| env | SAC @200K | CAT-SAC @200K | Δ | p | SAC last 10 | CAT-SAC last 10 | Δ | p | "
        "paper SAC | paper CAT-SAC | paper Δ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cost = ["", f"## Cost of each program ({mujoco_campaign.SEEDS_PER_PROGRAM} seeds each, one per core)",
            "", "env-steps/s: the env steps of the training chunks past the random phase over "
            "the chunks' time (compilation and evaluations left out), for the program (all its "
            "seeds) and per seed. CPU: the processor model of each segment's machine "
            "(`campaign.json`), as the machine under this campaign has changed between "
            "sessions: compare rates only between programs on the same model.", "",
            "| program | status | wall time (h, all segments) | env-steps/s (program) | "
            "per seed | CPU | commits |", "|---|---|---|---|---|---|---|"]
    cells_by_env = {}
    for env in suite.envs:
        cells = {algo: cell_text(cell_rows(results, env, algo, suite), mujoco_campaign.STEPS, f"{env} {algo}")
                 for algo in mujoco_campaign.ALGOS}
        cells_by_env[env] = cells
        for algo in mujoco_campaign.ALGOS:
            for run in suite.runs(env, algo):
                loaded = load(results, run)
                if not loaded:
                    cost.append(f"| {run.name} | not run yet | | | | | |")
                    continue
                rows, summary, record = loaded
                hours, sps = run_cost(rows, record, mujoco_campaign.SEEDS_PER_PROGRAM)
                done = summary.get("step", 0)
                status = "finished" if done >= run.total_steps else f"at step {done}"
                commits = ", ".join(c[:7] for c in record.get("commits", []))
                cost.append(f"| {run.name} | {status} | {hours:.2f} | {sps:.1f} | "
                            f"{sps / mujoco_campaign.SEEDS_PER_PROGRAM:.1f} | {cpu_models(record)} | "
                            f"{commits} |")
        paper = PAPER[suite.paper_env(env)]
        paper_cells = (f"{paper['sac'][0]:.1f} ± {paper['sac'][1]:.1f} | "
                       f"{paper['catsac'][0]:.1f} ± {paper['catsac'][1]:.1f} | "
                       f"{relative(paper['catsac'][0], paper['sac'][0])}")
        sac, cat = cells["sac"], cells["catsac"]
        row = [env]
        for i in (0, 1):  # final, last-10 mean
            a = None if isinstance(sac, str) else sac[i]
            b = None if isinstance(cat, str) else cat[i]
            row += [sac if a is None else mean_std(a), cat if b is None else mean_std(b)]
            if a is not None and b is not None:
                row += [relative(b.mean(), a.mean()), p_text(welch_p(b, a))]
            else:
                row += ["", ""]
        lines.append("| " + " | ".join(row) + f" | {paper_cells} |")
    return "\n".join(lines + paired_section(cells_by_env) + cost
                     + overhead_section(results, suite) + diagnostics_section(results, suite)) + "\n"


def progress(rows: list[dict], seeds: set[int]) -> str:
    """How far the least advanced of `seeds` is, as a table cell."""
    have = sorted({r["seed"] for r in rows} & seeds)
    if not have:
        return "not run yet"
    reached = min(max(r["step"] for r in rows if r["seed"] == s) for s in have)
    return f"at {reached // 1000}K" + ("" if len(have) == len(seeds) else
                                      f" ({len(have)} of {len(seeds)} seeds run)")


def value_at(steps, values, step: int):
    """Each seed's value at `step`, or None if the curve has no evaluation there."""
    hit = np.flatnonzero(steps == step)
    return values[:, hit[0]] if hit.size else None


def band(ax, steps, values, label, **style):
    mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
    (line,) = ax.plot(steps, mean, label=label, **style)
    ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)


def not_run_yet(ax) -> None:
    """An empty panel says so, instead of showing the default 0..1 axes."""
    ax.text(0.5, 0.5, "not run yet", transform=ax.transAxes, ha="center", va="center",
            color="0.5", fontsize=11)
    ax.set_yticks([])


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    return plt, EngFormatter


def finish_panel(ax, title: str, steps: int, formatter) -> None:
    """A learning-curve panel's title, axes, grid and legend ("not run yet" when empty)."""
    if not ax.lines:
        not_run_yet(ax)
    ax.set_title(title)
    ax.set_xlim(0, steps)
    ax.xaxis.set_major_formatter(formatter(sep=""))
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def suite_figures(results: str, out: str, suite: Suite) -> list[str]:
    """Fig. 1's learning curves and CAT-SAC's diagnostics of a suite's Table 1 cells."""
    plt, EngFormatter = pyplot()
    written = []
    fig, axes = plt.subplots(1, len(suite.envs), figsize=(4.2 * len(suite.envs), 3.6))
    for ax, env in zip(axes, suite.envs, strict=True):
        for algo, color in (("sac", "tab:blue"), ("catsac", "tab:red")):
            rows = cell_rows(results, env, algo, suite)
            if rows:
                steps, values = series(rows)
                band(ax, steps, values, f"{ALGO_NAMES[algo]} ({values.shape[0]} seeds)", color=color)
        finish_panel(ax, suite.panel(env), mujoco_campaign.STEPS, EngFormatter)
    axes[0].set_ylabel("evaluation return")
    fig.suptitle("CAT-SAC vs SAC: mean ± 1 std over seeds (deterministic policy, 10 episodes)")
    fig.tight_layout()
    written.append(save_png(fig, out, "fig1_learning_curves.png"))
    plt.close(fig)

    curves = []  # one per env: CAT-SAC's seeds of all its programs
    for env in suite.envs:
        dirs = [campaign.results_dir(results, run) for run in suite.runs(env, "catsac")]
        dirs = [d for d in dirs if os.path.exists(os.path.join(d, "metrics.csv"))]
        if dirs:
            first, *others = plot.load(dirs)
            for other in others:
                first.rows += other.rows
                first.seeds = sorted(set(first.seeds) | set(other.seeds))
            first.label = f"{env}/catsac"
            curves.append(first)
    if curves:
        fig = plot.diagnostics(curves, plt)
        written.append(save_png(fig, out, "diagnostics.png"))
        plt.close(fig)
    return written


def save_png(fig, out: str, name: str) -> str:
    path = os.path.join(out, name)
    fig.savefig(path + ".tmp", format="png", dpi=110, bbox_inches="tight")
    os.replace(path + ".tmp", path)
    return path


def write_text(path: str, text: str) -> str:
    with open(path + ".tmp", "w") as fh:
        fh.write(text)
    os.replace(path + ".tmp", path)
    return path


def report_command(argv: list[str] | None, doc: str, options: dict[str, tuple[str, str]],
                   write: Callable[[argparse.Namespace], list[str]]) -> int:
    """A report script's command line: `options` {flag: (default, help)} (the help names the
    default), `write(args)` the
    paths it wrote, each printed; a ValueError (results that cannot be reported) is one line
    on stderr and exit 2, and the last report stays whole."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    for flag, (default, text) in options.items():
        parser.add_argument(flag, default=default, help=f"{text} (default: %(default)s)")
    args = parser.parse_args(argv)
    try:
        written = write(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0
