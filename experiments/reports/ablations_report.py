"""Figures and tables of the ablation campaign from its copied CSVs alone (no training):

    python experiments/reports/ablations_report.py        # make ablations-report

Reads experiments/results/ablations/runs/ (experiments/campaigns/ablations_campaign.py copies runs there)
and Table 1's hopper runs in experiments/results/mujoco/runs/ (the full method and SAC), and
writes into experiments/results/ablations/: fig4ab.png, fig3.png, fig4cd.png (hopper) and
ablations.md; fig5.png (the sparse tasks) and sparse.md. Each table: per arm, the seeds that
reached the step, the mean ± std over them of the final evaluation return and of each seed's
mean over its last 10 evaluations, the change over the reference arm (the full method,
CAT-SAC) and a two-sided Welch t-test p-value against it. Arms not run yet are marked, so the
report can be drawn at any point of the campaign.
"""

from __future__ import annotations

import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import ablations_campaign as ablations
from experiments.campaigns import mujoco_campaign
from experiments.reports import aggregate_stats, mujoco_report, suite_report

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

FULL = "CAT-SAC (full)"
# Fig. 3's grid points, and the full method's value of each swept key (Table 2).
SWEPT = {"beta": (0.0, 0.5), "margin": (1.0, 30.0)}
FULL_VALUE = {"beta": 0.1, "margin": 10.0}
LABELS = {"real": "CAT-SAC real (interpolated levels)", "rnd": "CAT-SAC with RND curiosity",
          "icm": "CAT-SAC with ICM curiosity", "rev": "CAT-SAC rev (h = H~ - k)",
          "bonus-rnd": "SAC + RND bonus", "bonus-icm": "SAC + ICM bonus", "sac": "SAC",
          "catsac": FULL}


def program_rows(results: str, runs: list, point: dict | None = None) -> list[dict]:
    """The rows of every seed of an arm's programs in `results`; a sweep's rows at `point`."""
    rows = []
    for run in runs:
        loaded = suite_report.load(results, run)
        rows += loaded[0] if loaded else []
    if point:
        rows = [r for r in rows if all(r.get(k) == v for k, v in point.items())]
    return rows


def hopper_arms(results: str, mujoco_results: str, figure: str) -> list[tuple[str, list[dict]]]:
    """(label, rows) of a hopper figure's arms: the full method and SAC (Table 1's runs), then
    the figure's own."""
    env = ablations.ABLATION_ENV
    arms = [(FULL, suite_report.cell_rows(mujoco_results, env, "catsac", mujoco_report.BRAX)),
            ("SAC", suite_report.cell_rows(mujoco_results, env, "sac", mujoco_report.BRAX))]
    for arm in ablations.FIGURES[figure]:
        runs = ablations.ablation_runs(arm)
        if arm in SWEPT:
            arms += [(f"CAT-SAC {arm}={value:g}", program_rows(results, runs, {arm: value}))
                     for value in SWEPT[arm]]
        else:
            arms.append((LABELS[arm], program_rows(results, runs)))
    return arms


def sparse_arms(results: str, task: str) -> list[tuple[str, list[dict]]]:
    return [(LABELS[arm], program_rows(results, ablations.sparse_runs(task, arm)))
            for arm in ("catsac", "sac", "bonus-rnd", "bonus-icm")]


def reached(rows: list[dict], step: int) -> list[int]:
    """The seeds whose evaluations reach `step`."""
    last = {}
    for r in rows:
        last[r["seed"]] = max(last.get(r["seed"], 0), r["step"])
    return sorted(s for s, at in last.items() if at >= step)


def table(arms: list[tuple[str, list[dict]]], step: int, improvement: bool = False) -> list[str]:
    """Markdown rows comparing every arm with the first (the reference); with `improvement`,
    also rliable's probability that a seed of the arm beats a seed of the reference on the
    last-10 mean, with its 95% stratified-bootstrap interval where it means something
    (`aggregate_stats.improvement_text`)."""
    extra = (" P(arm > full), last 10 |", "---|") if improvement else ("", "")
    lines = [f"| arm | seeds at {step // 1000}K | return @{step // 1000}K | Δ | p | "
             f"mean of last {suite_report.LAST} evals | Δ | p |{extra[0]}",
             f"|---|---|---|---|---|---|---|---|{extra[1]}"]
    stats = {}
    for label, rows in arms:
        seeds = reached(rows, step)
        stats[label] = suite_report.final_stats(rows, step, set(seeds), label) if seeds else None
    ref = stats[arms[0][0]]
    for label, rows in arms:
        if stats[label] is None:
            status = suite_report.progress(rows, set(range(mujoco_campaign.SEEDS)))
            lines.append(f"| {label} | {status} | | | | | | |" + (" |" if improvement else ""))
            continue
        final, last = stats[label]
        cells = [label, str(len(final))]
        for i, values in enumerate((final, last)):
            cells.append(suite_report.mean_std(values))
            if ref is None or label == arms[0][0]:
                cells += ["", ""]
            else:
                cells += [suite_report.relative(values.mean(), ref[i].mean()),
                          suite_report.p_text(suite_report.welch_p(values, ref[i]))]
        if improvement:
            cells.append("" if ref is None or label == arms[0][0] else
                         aggregate_stats.improvement_text(last, ref[1]))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def ablations_md(results: str, mujoco_results: str) -> str:
    step = mujoco_campaign.STEPS
    intro = {
        "fig4ab": "Fig. 4a-b: the temperature table (real: interpolated levels; rev: the level "
                  "subtracted from the target entropy) and the curiosity model (RND, ICM instead "
                  "of X-RND).",
        "fig3": f"Fig. 3: X-RND's importance weight beta (full method {FULL_VALUE['beta']:g}) and "
                f"margin m (full method {FULL_VALUE['margin']:g}), one varied at a time (each a "
                "vmapped sweep of two grid points).",
        "fig4cd": "Fig. 4c-d: SAC with an intrinsic reward (RND or ICM curiosity, normalised, "
                  "weight eta = bonus_scale) beside SAC and CAT-SAC.",
    }
    lines = [f"# Ablations on {ablations.ABLATION_ENV} (Brax, mjx), {step // 1000}K env steps, "
             "float32", "",
             "Seeds 0-3; the full method's and SAC's runs are Table 1's (experiments/results/"
             "mujoco). Δ: relative change over the full method; p: two-sided Welch t-test "
             "against it over the seeds (4 a side: only large differences reach p < 0.05). "
             "P(arm > full): the probability that a seed of the arm beats a seed of the full "
             "method on its last-10 mean (the Mann-Whitney U over 4 x 4 pairs, ties half; 0.5: "
             "no difference), with its 95% stratified-bootstrap interval "
             f"({aggregate_stats.REPS} replications; rliable, experiments/reports/aggregate_stats.py) "
             "unless every pair falls one way or the interval is a point (then the number of pairs "
             "it counts).", ""]
    for figure in ablations.FIGURES:
        lines += [f"## {intro[figure]}", "",
                  *table(hopper_arms(results, mujoco_results, figure), step, improvement=True), ""]
    return "\n".join(lines)


def sparse_md(results: str) -> str:
    step = ablations.SPARSE_STEPS
    lines = [f"# Sparse rewards, {step // 1000}K env steps, seeds 0-3", "",
             f"The anchor task (`reward=anchors`) on {ablations.ANCHOR_ENV}: +1 per anchor the "
             "torso passes, anchors every "
             + " or ".join(f"{v:g} m ({k})" for k, v in ablations.ANCHOR_INTERVALS.items())
             + "; and DeepMind Control's " + ", ".join(ablations.DMC_SPARSE) + " (MuJoCo "
             "Playground). Δ and p against CAT-SAC.", ""]
    for task in ablations.sparse_tasks():
        lines += [f"## {task}", "", *table(sparse_arms(results, task), step), ""]
    return "\n".join(lines)


def _panel(ax, arms, title: str, steps_max: int) -> None:
    from matplotlib.ticker import EngFormatter

    for label, rows in arms:
        if rows:
            steps, values = suite_report.series(rows)
            if steps.size:
                suite_report.band(ax, steps, values, f"{label} ({values.shape[0]} seeds)")
    ax.set_title(title)
    ax.set_xlim(0, steps_max)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def figures(results: str, mujoco_results: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    env = ablations.ABLATION_ENV
    for figure, title in (("fig4ab", "temperature table and curiosity model"),
                          ("fig4cd", "intrinsic-reward baselines")):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        _panel(ax, hopper_arms(results, mujoco_results, figure), f"{env} (mjx): {title}",
               mujoco_campaign.STEPS)
        ax.set_ylabel("evaluation return")
        written.append(suite_report.save_png(fig, results, f"{figure}.png"))
        plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    arms = hopper_arms(results, mujoco_results, "fig3")
    for ax, key in zip(axes, SWEPT, strict=True):
        mine = [(f"{FULL} {key}={FULL_VALUE[key]:g}" if label == FULL else label, rows)
                for label, rows in arms if label in (FULL, "SAC") or f" {key}=" in label]
        _panel(ax, mine, f"{env} (mjx): X-RND {key}", mujoco_campaign.STEPS)
    axes[0].set_ylabel("evaluation return")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, results, "fig3.png"))
    plt.close(fig)
    tasks = list(ablations.sparse_tasks())
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        _panel(ax, sparse_arms(results, task), task, ablations.SPARSE_STEPS)
    axes[0][0].set_ylabel("evaluation return (anchors passed / DMC reward)")
    fig.suptitle("Sparse rewards: mean ± 1 std over seeds (deterministic policy, 10 episodes)")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, results, "fig5.png"))
    plt.close(fig)
    return written


def write_report(results: str, mujoco_results: str) -> list[str]:
    os.makedirs(results, exist_ok=True)
    texts = {"ablations.md": ablations_md(results, mujoco_results), "sparse.md": sparse_md(results)}
    return [*(suite_report.write_text(os.path.join(results, name), text) for name, text in texts.items()),
            *figures(results, mujoco_results)]


def main(argv: list[str] | None = None) -> int:
    return suite_report.report_command(argv, __doc__, {
        "--results": (ablations.RESULTS, "the ablation campaign's results"),
        "--mujoco-results": (mujoco_campaign.RESULTS, "Table 1's results"),
    }, lambda args: write_report(args.results, args.mujoco_results))


if __name__ == "__main__":
    sys.exit(main())
