"""One verdict over both suites: CAT-SAC against SAC on Brax's four MuJoCo ports and on
Gymnasium's four MuJoCo tasks, pooled with rliable's statistics (experiments/reports/aggregate_stats.py),
from the campaigns' copied CSVs alone (no training):

    python experiments/reports/pooled_report.py        # make pooled-report

Reads the Table 1 cells of experiments/results/mujoco/runs/ and experiments/results/gym/runs/
and writes into experiments/results/pooled/: report.md (interquartile mean and mean of
normalised scores with 95% stratified-bootstrap intervals and the probability of improvement,
per suite and pooled, on the final evaluation and on the last-10 mean; per task; robot by
robot, both suites beside the paper; the seeds a cell would need to detect a gain),
profiles.png (performance profiles) and aggregate_curves.png (IQM over training). A task
enters once both its cells have all seeds at the last step; the others are listed as not
complete.
"""

from __future__ import annotations

import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np

from experiments.campaigns import gym_campaign, mujoco_campaign
from experiments.reports import aggregate_stats as stats
from experiments.reports import gym_report, suite_report
from experiments.reports import mujoco_report as report

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(REPO, "experiments", "results", "pooled")
SUITES = {"Brax": (report.BRAX, mujoco_campaign.RESULTS),
          "Gymnasium": (gym_report.GYM, gym_campaign.RESULTS)}
METRICS = ("final", "last-10 mean")  # final_stats' two values, in its order
STEP = mujoco_campaign.STEPS
GAIN = 0.10  # the smallest gain the power table asks about, beside the paper's own
TAUS = np.linspace(0.0, 2.0, 81)


def _label(suite: str, env: str) -> str:
    return f"{suite} {gym_campaign.short_name(env) if '/' in env else env}"


def collect(results: dict[str, str]) -> tuple[list[dict], list[str]]:
    """The complete tasks ({suite, env, label, paper_env, cells: {algo: (final, last10)},
    curves: {algo: (steps, values)}}) and the labels of those not complete yet."""
    tasks, missing = [], []
    for suite_name, (suite, _) in SUITES.items():
        for env in suite.envs:
            label = _label(suite_name, env)
            cells, curves = {}, {}
            for algo in mujoco_campaign.ALGOS:
                rows = suite_report.cell_rows(results[suite_name], env, algo, suite)
                cell = suite_report.final_stats(rows, STEP, what=f"{label} {algo}") if rows else None
                if cell is None or len(cell[0]) < mujoco_campaign.SEEDS:
                    break
                cells[algo], curves[algo] = cell, suite_report.series(rows, last_step=STEP)
            if len(cells) < len(mujoco_campaign.ALGOS):
                missing.append(label)
                continue
            tasks.append({"suite": suite_name, "env": env, "label": label, "cells": cells,
                          "paper_env": suite.paper_env(env), "curves": curves})
    return tasks, missing


def normalised(tasks: list[dict], metric: int) -> dict[str, np.ndarray]:
    """{algo: [seeds, tasks]}: each task's scores over SAC's mean score on it (same metric)."""
    scale = [t["cells"]["sac"][metric].mean() for t in tasks]
    return {algo: np.stack([t["cells"][algo][metric] / s for t, s in zip(tasks, scale, strict=True)],
                           axis=1) for algo in mujoco_campaign.ALGOS}


def groups(tasks: list[dict]) -> dict[str, list[dict]]:
    """Each suite's complete tasks, then all of them pooled (a group with no task is left out)."""
    def name(group: str, mine: list) -> str:
        return f"{group} ({len(mine)} task{'' if len(mine) == 1 else 's'})"

    out = {name(suite, mine): mine for suite in SUITES
           if (mine := [t for t in tasks if t["suite"] == suite])}
    if len(out) > 1:
        out[name("pooled", tasks)] = tasks
    return out


def _ci(point: float, low: float, high: float) -> str:
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


def aggregate_table(tasks: list[dict]) -> list[str]:
    lines = ["| tasks | score | SAC IQM | CAT-SAC IQM | SAC mean | CAT-SAC mean | "
             "P(CAT-SAC > SAC) |", "|---|---|---|---|---|---|---|"]
    for name, mine in groups(tasks).items():
        for metric, metric_name in enumerate(METRICS):
            scores = normalised(mine, metric)
            cells = [name, metric_name]
            for aggregate in (stats.iqm, stats.mean):
                cells += [_ci(*stats.interval(scores[algo], aggregate))
                          for algo in mujoco_campaign.ALGOS]
            cells.append(_ci(*stats.improvement(scores["catsac"], scores["sac"])))
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def task_table(tasks: list[dict]) -> list[str]:
    lines = ["| task | SAC last 10 | CAT-SAC last 10 | Δ | P(CAT-SAC > SAC), last 10 | "
             "P(CAT-SAC > SAC), final |", "|---|---|---|---|---|---|"]
    for task in tasks:
        sac, cat = task["cells"]["sac"], task["cells"]["catsac"]
        p = [stats.improvement_text(cat[m], sac[m]) for m in (1, 0)]
        lines.append(f"| {task['label']} | {suite_report.mean_std(sac[1])} | "
                     f"{suite_report.mean_std(cat[1])} | "
                     f"{suite_report.relative(cat[1].mean(), sac[1].mean())} | {p[0]} | {p[1]} |")
    return lines


def suites_table(tasks: list[dict]) -> list[str]:
    """Per robot, SAC's final return and CAT-SAC's relative change on each suite beside the
    paper's (Gym's tasks), with the Welch p of each suite's difference."""
    done = {(t["suite"], t["paper_env"]): t["cells"] for t in tasks}
    lines = ["| robot | SAC: paper | " + " | ".join(f"SAC: {s}" for s in SUITES) + " | Δ: paper | "
             + " | ".join(f"Δ: {s} (p)" for s in SUITES) + " |",
             "|---|---|" + "---|" * (2 * len(SUITES) + 1)]
    for robot, paper in suite_report.PAPER.items():
        sac_cells, delta_cells = [], []
        for suite in SUITES:
            cells = done.get((suite, robot))
            if cells is None:
                sac_cells.append("not complete")
                delta_cells.append("not complete")
                continue
            sac, cat = cells["sac"][0], cells["catsac"][0]
            sac_cells.append(suite_report.mean_std(sac))
            delta_cells.append(f"{suite_report.relative(cat.mean(), sac.mean())} "
                               f"({suite_report.p_text(suite_report.welch_p(cat, sac))})")
        lines.append(f"| {robot} | {paper['sac'][0]:.1f} ± {paper['sac'][1]:.1f} | "
                     + " | ".join(sac_cells) + " | "
                     + suite_report.relative(paper["catsac"][0], paper["sac"][0]) + " | "
                     + " | ".join(delta_cells) + " |")
    return lines


def power_table(tasks: list[dict]) -> list[str]:
    lines = ["| task | SAC sd | CAT-SAC sd | paper's gain | seeds per cell for it | seeds per "
             f"cell for +{GAIN:.0%} |", "|---|---|---|---|---|---|"]
    for task in tasks:
        sac, cat = task["cells"]["sac"][1], task["cells"]["catsac"][1]
        sd = float(np.sqrt((sac.var(ddof=1) + cat.var(ddof=1)) / 2))
        paper = suite_report.PAPER[task["paper_env"]]
        paper_gain = paper["catsac"][0] / paper["sac"][0] - 1
        needed = [stats.seeds_needed(gain * sac.mean(), sd) for gain in (paper_gain, GAIN)]
        cells = [str(n) if n is not None else "> 1000" for n in needed]
        lines.append(f"| {task['label']} | {sac.std(ddof=1):.0f} | {cat.std(ddof=1):.0f} | "
                     f"{paper_gain:+.0%} | {cells[0]} | {cells[1]} |")
    return lines


def report_md(tasks: list[dict], missing: list[str]) -> str:
    entered = ", ".join(t["label"] for t in tasks) or "none yet"
    lines = [
        "# CAT-SAC against SAC over both suites (rliable)", "",
        f"Tasks: the Table 1 cells of both campaigns, seeds 0-3, {STEP // 1000}K env steps. "
        f"Complete: {entered}." + (f" Not complete yet: {', '.join(missing)}." if missing else ""),
        "",
        "Scores: per task, each seed's evaluation return (10 deterministic episodes) at "
        f"{STEP // 1000}K (*final*) or its mean over the last 10 evaluations (*last-10 mean*), "
        "divided by SAC's mean over the 4 seeds of the same score on that task. So SAC's "
        "normalised mean is 1 on every task and CAT-SAC's reads as its return relative to "
        "SAC's, the paper's Δ. No random-policy reference: the campaigns do not run a random "
        "policy, and a policy that only stands scores close to SAC on some tasks (Gymnasium's "
        "Ant pays 1 a step for staying upright: ~1000 for standing still), which would make "
        "a zero-to-SAC scale unstable there. The probability of improvement does not depend on the "
        "normalisation.", "",
        "IQM: the interquartile mean of all runs' normalised scores (the middle 50%, so one "
        "outlier seed moves it little); mean: their plain mean. Intervals: 95% stratified "
        f"bootstrap ({stats.REPS} replications, seeds resampled within each task). "
        "P(CAT-SAC > SAC): the chance that a CAT-SAC seed beats a SAC seed on the same task "
        "(ties half), averaged over tasks; 0.5 is no difference. Computed with rliable "
        "(Agarwal et al., NeurIPS 2021).", "",
        "## Aggregates", "", *aggregate_table(tasks), "",
        "## Per task", "",
        "P(CAT-SAC > SAC) of the task's seeds with its 95% stratified-bootstrap interval; where "
        "every pair of seeds falls one way the interval cannot leave 0 or 1, so the cell gives "
        "the number of pairs instead.", "", *task_table(tasks), "",
        "## The two suites and the paper, robot by robot", "",
        f"The final evaluation at {STEP // 1000}K (mean ± std over the 4 seeds, the paper's over "
        "its 6 runs on Gym's v2-era tasks): SAC's return on each suite beside the paper's "
        "SAC, and CAT-SAC's relative change over SAC with its Welch p. Brax's ports differ from "
        "Gym's tasks in physics, rewards and observations, so their returns only show the scale; "
        "Gymnasium's v5 tasks are Gym's maintained successors, so its SAC column is the one "
        "to set beside the paper's.", "",
        *suites_table(tasks), "",
        "## Seeds needed", "",
        "How many seeds per cell a two-sided two-sample t-test (alpha 0.05) needs for 80% "
        "power to detect CAT-SAC's mean exceeding SAC's by the paper's relative gain on that "
        f"task, and by +{GAIN:.0%}, if both cells had the spread measured here (sd: the n - 1 "
        "standard deviation of the last-10 means over our 4 seeds, itself uncertain with 4 "
        "seeds).", "", *power_table(tasks), ""]
    return "\n".join(lines)


def figures(tasks: list[dict], out: str) -> list[str]:
    plt, EngFormatter = suite_report.pyplot()
    colors = {"sac": "tab:blue", "catsac": "tab:red"}
    chosen = groups(tasks)
    written = []
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.4 * len(chosen), 3.6), squeeze=False)
    for ax, (name, mine) in zip(axes[0], chosen.items(), strict=True):
        scores = normalised(mine, 1)
        for algo in mujoco_campaign.ALGOS:
            point, low, high = stats.profile(scores[algo], TAUS)
            ax.plot(TAUS, point, color=colors[algo], label=suite_report.ALGO_NAMES[algo])
            ax.fill_between(TAUS, low, high, color=colors[algo], alpha=0.2, lw=0)
        ax.set(title=name, xlabel="normalised score τ (last-10 mean / SAC's mean)",
               ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("fraction of runs with score > τ")
    fig.suptitle("Performance profiles with 95% stratified-bootstrap bands")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, out, "profiles.png"))
    plt.close(fig)

    fig, axes = plt.subplots(1, len(chosen), figsize=(4.4 * len(chosen), 3.6), squeeze=False)
    for ax, (name, mine) in zip(axes[0], chosen.items(), strict=True):
        for algo in mujoco_campaign.ALGOS:
            steps, per_task = _common_curves(mine, algo)
            point, low, high = stats.iqm_curve(per_task)
            ax.plot(steps, point, color=colors[algo], label=suite_report.ALGO_NAMES[algo])
            ax.fill_between(steps, low, high, color=colors[algo], alpha=0.2, lw=0)
        ax.set(title=name, xlabel="env steps", xlim=(0, STEP))
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("IQM of return / SAC's last-10 mean")
    fig.suptitle("IQM over training with 95% stratified-bootstrap bands")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, out, "aggregate_curves.png"))
    plt.close(fig)
    return written


def _common_curves(tasks: list[dict], algo: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, [seeds, tasks, steps]): every task's evaluations at the steps all have, each
    over SAC's last-10 mean on that task (the scale of the profiles)."""
    steps = sorted(set.intersection(*(set(t["curves"][algo][0].tolist()) for t in tasks)))
    per_task = []
    for task in tasks:
        have, values = task["curves"][algo]
        index = np.searchsorted(have, steps)
        per_task.append(values[:, index] / task["cells"]["sac"][1].mean())
    return np.asarray(steps), np.stack(per_task, axis=1)


def report_files(results: dict[str, str], out: str) -> list[str]:
    tasks, missing = collect(results)
    os.makedirs(out, exist_ok=True)
    text = report_md(tasks, missing)  # made before anything is written
    written = [suite_report.write_text(os.path.join(out, "report.md"), text)]
    return written + (figures(tasks, out) if tasks else [])


def main(argv: list[str] | None = None) -> int:
    return suite_report.report_command(argv, __doc__, {
        "--brax-results": (mujoco_campaign.RESULTS, "Brax's Table 1 results"),
        "--gym-results": (gym_campaign.RESULTS, "Gymnasium's Table 1 results"),
        "--out": (OUT, "where to write"),
    }, lambda args: report_files({"Brax": args.brax_results, "Gymnasium": args.gym_results}, args.out))


if __name__ == "__main__":
    sys.exit(main())
