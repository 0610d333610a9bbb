"""Figures and tables of the MuJoCo campaign from its copied CSVs alone (no training):

    python experiments/reports/mujoco_report.py        # make mujoco-report

Reads experiments/results/mujoco/runs/ (what experiments/campaigns/mujoco_campaign.py copies there) and
writes, next to it: fig1_learning_curves.png (Fig. 1's style: mean +- 1 std over seeds per env),
diagnostics.png (CAT-SAC's temperature per curiosity level, the fraction of update states at
each level, entropy against target), table1.md (Table 1, CAT-SAC minus SAC seed by seed,
each run's cost), baseline.png and baseline.md (our SAC, with our and with Brax's target
entropy, beside Brax's SAC on halfcheetah), precision.png and precision.md (CAT-SAC in
bfloat16 beside the same seeds in float32). Cells not run yet are marked as such, so the
report can be drawn at any point of the campaign.
"""

from __future__ import annotations

import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import mujoco_campaign
from experiments.reports.suite_report import (
    STD_NOTE,
    Suite,
    band,
    cell_rows,
    final_stats,
    finish_panel,
    last_mean,
    load,
    mean_std,
    p_text,
    progress,
    pyplot,
    relative,
    report_command,
    save_png,
    series,
    suite_figures,
    table1,
    value_at,
    welch_p,
    write_text,
)

BRAX = Suite(
    "Brax/MJX", mujoco_campaign.ENVS, mujoco_campaign.table1_runs, lambda env: env,
    lambda env: f"{env} (Brax, mjx)",
    "Paper: Table 1 of the CAT-SAC paper, **Gym's** MuJoCo tasks (6 runs), not Brax's: "
    "the environments differ (physics, rewards, observations), so only the direction of "
    "the comparison carries over, not the numbers.")


BRAX_CURVE = "Brax SAC (target entropy -0.5|A| = -3)"
BASELINE_CURVES = ("catsac_jax SAC (target entropy -|A| = -6)",
                   "catsac_jax SAC (target entropy -3, as Brax)", BRAX_CURVE)


def baseline(results: str) -> tuple[str, dict]:
    """Our SAC (seeds 0-2 of the 4-seed baseline programs, with our target entropy and with
    Brax's) beside Brax's SAC."""
    seeds, step = set(mujoco_campaign.BASELINE_SEEDS), mujoco_campaign.BASELINE_STEPS
    curves = {}
    baseline_runs = (mujoco_campaign.BASELINE, mujoco_campaign.BASELINE_TE3, mujoco_campaign.BRAX)
    for name, run in zip(BASELINE_CURVES, baseline_runs, strict=True):
        loaded = load(results, run)
        if loaded:
            curves[name] = series(loaded[0], seeds=seeds, last_step=step)
    lines = ["# Baseline: our SAC beside Brax's SAC, halfcheetah (mjx), 100K env steps", "",
             "Both: 1 env, one update per env step, batch 256, 2x256 MLPs, lr 3e-4, 5000 uniform "
             "random steps, 10 deterministic evaluation episodes every 1000 steps (Brax: at 0, "
             "then from 6000 on), seeds 0-2. Brax's replay buffer holds 1e6 transitions, ours "
             "200K (= the run's length: never full, so it samples exactly as a 1e6 one would; "
             "tests/test_mujoco_campaign.py). "
             "Brax's SAC fixes its target entropy at -0.5|A|, ours uses the paper's -|A|. "
             + STD_NOTE, "",
             "| trainer | seeds | return @50K | return @100K | mean of last 10 evals | per seed @100K |",
             "|---|---|---|---|---|---|"]
    stats = {}
    for name, (steps, values) in curves.items():
        if not steps.size:
            continue
        final, half = value_at(steps, values, step), value_at(steps, values, 50_000)
        last = last_mean(steps, values, name) if final is not None else None
        stats[name] = (final, last)
        per_seed = ", ".join(f"{v:.0f}" for v in final) if final is not None else "—"
        lines.append(f"| {name} | {values.shape[0]} | "
                     f"{mean_std(half) if half is not None else '—'} | "
                     f"{mean_std(final) if final is not None else 'not reached'} | "
                     f"{mean_std(last) if last is not None else '—'} | {per_seed} |")
    brax = stats.get(BRAX_CURVE, (None, None))
    for name, (a_final, a_last) in stats.items():
        if name == BRAX_CURVE or a_final is None or brax[0] is None:
            continue
        b_final, b_last = brax
        gap = abs(a_last.mean() - b_last.mean())
        spread = max(a_last.std(), b_last.std())
        lines += ["", f"{name} vs Brax: difference of the last-10 means: {gap:.1f}; the larger "
                  f"seed std: {spread:.1f}; Welch p (last-10 means) = "
                  f"{p_text(welch_p(a_last, b_last))}, (return @100K) = "
                  f"{p_text(welch_p(a_final, b_final))}. "
                  + ("The curves differ by more than the seed spread."
                     if gap > spread else "The curves agree within the seed spread.")]
    return "\n".join(lines) + "\n", curves


def precision_check(results: str) -> tuple[str, dict]:
    """CAT-SAC with precision=bfloat16 beside the same seeds' float32 Table 1 runs, up to the
    bf16 runs' length: is the bf16 mean within the float32 seed spread?"""
    seeds, step = set(mujoco_campaign.BF16_SEEDS), mujoco_campaign.BF16_STEPS
    lines = [f"# CAT-SAC in bfloat16 beside float32, seeds {min(seeds)}-{max(seeds)}, "
             f"{step // 1000}K env steps", "",
             "`precision=bfloat16` (every network's matmul inputs in bf16, float32 accumulation, "
             "parameters and losses) against the float32 Table 1 programs' first "
             f"{step // 1000}K steps of the same seeds; all other keys equal. Within spread: "
             "|bf16 mean - float32 mean| <= the float32 seeds' std. "
             + STD_NOTE, "",
             f"| env | float32 @{step // 1000}K | bfloat16 @{step // 1000}K | Δ | within spread "
             "| float32 last 10 | bfloat16 last 10 | p (last 10) |",
             "|---|---|---|---|---|---|---|---|"]
    curves = {}
    for env in mujoco_campaign.BF16_ENVS:
        f32_rows = [r for r in cell_rows(results, env, "catsac", BRAX) if r["seed"] in seeds]
        loaded = load(results, mujoco_campaign.bf16_run(env))
        runs = {"float32": f32_rows, "bfloat16": loaded[0] if loaded else []}
        curves[env] = {p: series(rows, seeds=seeds, last_step=step) for p, rows in runs.items()
                       if rows}
        stats = {p: final_stats(rows, step, seeds, f"{env} {p}") if rows else None
                 for p, rows in runs.items()}
        done = {p: s is not None and len(s[0]) == len(seeds) for p, s in stats.items()}
        if not all(done.values()):
            cells = [mean_std(stats[p][0]) if done[p] else progress(runs[p], seeds)
                     for p in ("float32", "bfloat16")]
            lines.append(f"| {env} | {cells[0]} | {cells[1]} | | | | | |")
            continue
        (f_final, f_last), (b_final, b_last) = stats["float32"], stats["bfloat16"]
        within = abs(b_final.mean() - f_final.mean()) <= f_final.std()
        lines.append(f"| {env} | {mean_std(f_final)} | {mean_std(b_final)} | "
                     f"{relative(b_final.mean(), f_final.mean())} | {'yes' if within else 'no'} | "
                     f"{mean_std(f_last)} | {mean_std(b_last)} | {p_text(welch_p(b_last, f_last))} |")
    return "\n".join(lines) + "\n", curves


def figures(results: str, out: str, baseline_curves: dict, precision_curves: dict) -> list[str]:
    plt, EngFormatter = pyplot()
    written = suite_figures(results, out, BRAX)

    if any(precision_curves.values()):
        envs = list(precision_curves)
        fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.6), squeeze=False)
        for ax, env in zip(axes[0], envs, strict=True):
            for p, (steps, values) in precision_curves[env].items():
                color = {"float32": "tab:red", "bfloat16": "tab:purple"}[p]
                band(ax, steps, values, f"CAT-SAC {p} ({values.shape[0]} seeds)", color=color)
            finish_panel(ax, f"{env} (Brax, mjx)", mujoco_campaign.BF16_STEPS, EngFormatter)
        axes[0][0].set_ylabel("evaluation return")
        fig.suptitle("CAT-SAC: bfloat16 vs float32 matmuls, same seeds, mean ± 1 std")
        fig.tight_layout()
        written.append(save_png(fig, out, "precision.png"))
        plt.close(fig)

    if baseline_curves:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        colors = dict(zip(BASELINE_CURVES, ("tab:blue", "tab:orange", "tab:green"), strict=True))
        for name, (steps, values) in baseline_curves.items():
            color = colors[name]
            band(ax, steps, values, f"{name} ({values.shape[0]} seeds)", color=color)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_xlabel("env steps")
        ax.set_ylabel("evaluation return")
        ax.set_title("halfcheetah (mjx): our SAC vs Brax's SAC, mean ± 1 std")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        written.append(save_png(fig, out, "baseline.png"))
        plt.close(fig)
    return written


def report(results: str) -> list[str]:
    os.makedirs(results, exist_ok=True)
    # Every table is made before any file is written: a run that cannot be reported leaves
    # the last report whole.
    texts = {"table1.md": table1(results, BRAX)}
    texts["baseline.md"], base_curves = baseline(results)
    texts["precision.md"], precision_curves = precision_check(results)
    written = [write_text(os.path.join(results, name), text) for name, text in texts.items()]
    return written + figures(results, results, base_curves, precision_curves)


def main(argv: list[str] | None = None) -> int:
    return report_command(argv, __doc__, {
        "--results": (mujoco_campaign.RESULTS, "the campaign's results directory"),
    }, lambda args: report(args.results))


if __name__ == "__main__":
    sys.exit(main())
