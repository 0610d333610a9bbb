"""The bfloat16 learning check from its copied CSVs alone (no training):

    python experiments/reports/precision_report.py        # make precision-report

Reads experiments/results/precision/runs/ (what experiments/campaigns/precision_campaign.py
copies there) and the float32 Table 1 cells of the same seeds (experiments/results/mujoco/runs/),
and writes into experiments/results/precision/: precision.md (per env and algorithm: the return
at 200K and the mean of the last 10 evaluations in both precisions, Welch and paired p, what
each program cost per 1K steps; then the verdict) and precision.png (the curves). A cell not
run yet is marked as such, so the report can be drawn at any point of the campaign.

The verdict: bfloat16 loses beyond noise in a cell where its last-10 mean lies below float32's
with a two-sided Welch p below 0.05 (Table 1's test, on 4 seeds a side). `precision=auto` may
pick bfloat16 only once every cell is complete and none loses: the verdict line names the
value of catsac_jax.host.precision_probe.BF16_LEARNS_AS_WELL that the results support (a test
holds the two together).
"""

from __future__ import annotations

import math
import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import mujoco_campaign, precision_campaign
from experiments.reports.mujoco_report import BRAX
from experiments.reports.suite_report import (
    ALGO_NAMES,
    RANDOM_STEPS,
    STD_NOTE,
    band,
    chunks,
    cpu_models,
    final_stats,
    finish_panel,
    load,
    mean_std,
    p_text,
    paired_t_p,
    progress,
    pyplot,
    relative,
    report_command,
    save_png,
    series,
    welch_p,
    write_text,
)

STEP = mujoco_campaign.STEPS
SEEDS = set(range(mujoco_campaign.SEEDS))
ALPHA = 0.05


def cell(results: str, runs) -> tuple[list[dict], list[dict]]:
    """A cell's metrics rows and campaign records over its programs `runs`."""
    rows, records = [], []
    for run in runs:
        loaded = load(results, run)
        if loaded:
            rows += loaded[0]
            records.append(loaded[2])
    return rows, records


def seconds_per_1k(rows: list[dict]) -> float:
    """Training seconds per 1K env steps past the random phase (evaluations and compilation
    left out), over the seeds' programs (each program's chunks, seed by seed)."""
    learning = []
    for seed in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == seed]
        learning += [(b - a, t) for a, b, t in chunks(mine) if a >= RANDOM_STEPS]
    steps = sum(n for n, _ in learning)
    return 1000 * sum(t for _, t in learning) / steps if steps else math.nan


def cells(results: str, table1_results: str) -> list[dict]:
    """One entry per (env, algo): both precisions' rows, and the statistics where both are
    complete at STEP on every seed."""
    out = []
    for env in precision_campaign.ENVS:
        for algo in precision_campaign.ALGOS:
            f32, f32_records = cell(table1_results, BRAX.runs(env, algo))
            f32 = [r for r in f32 if r["seed"] in SEEDS]
            b16, records = cell(results, precision_campaign.bf16_runs(env, algo))
            stats = {p: final_stats(rows, STEP, SEEDS, f"{env} {algo} {p}") if rows else None
                     for p, rows in (("float32", f32), ("bfloat16", b16))}
            done = all(s is not None and len(s[0]) == len(SEEDS) for s in stats.values())
            out.append({"env": env, "algo": algo, "rows": {"float32": f32, "bfloat16": b16},
                        "records": {"float32": f32_records, "bfloat16": records},
                        "sides": stats, "stats": stats if done else None})
    return out


def loses(cell: dict) -> bool:
    (_, f_last), (_, b_last) = cell["stats"]["float32"], cell["stats"]["bfloat16"]
    return b_last.mean() < f_last.mean() and welch_p(b_last, f_last) < ALPHA


def verdict(found: list[dict]) -> bool | None:
    """The BF16_LEARNS_AS_WELL the results support: None while a cell is incomplete, False
    where bfloat16 loses beyond noise in some cell, else True."""
    if any(c["stats"] is None for c in found):
        return None
    return not any(loses(c) for c in found)


def text(found: list[dict]) -> str:
    lines = [f"# bfloat16 beside float32: SAC and CAT-SAC, {' and '.join(precision_campaign.ENVS)}, "
             f"seeds 0-{len(SEEDS) - 1}, {STEP // 1000}K env steps", "",
             "`precision=bfloat16` (every network's matmul inputs in bf16, float32 accumulation, "
             "parameters and losses) against the float32 Table 1 programs of the same seeds "
             "(experiments/results/mujoco/): the same keys, code and seeds; seed s of both starts "
             "from the same networks and random-phase data, so the seeds pair up. Loses beyond "
             f"noise: the bf16 last-10 mean below float32's with Welch p < {ALPHA} (Table 1's "
             "test). " + STD_NOTE, "",
             f"| env | algo | float32 @{STEP // 1000}K | bfloat16 @{STEP // 1000}K | Δ | "
             "float32 last 10 | bfloat16 last 10 | Δ last 10 | Welch p (last 10) | "
             "paired p (last 10) | loses beyond noise |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in found:
        name = f"| {c['env']} | {ALGO_NAMES[c['algo']]} |"
        if c["stats"] is None:
            reached = [mean_std(side[0]) if side is not None and len(side[0]) == len(SEEDS)
                       else progress(c["rows"][p], SEEDS) for p, side in c["sides"].items()]
            lines.append(f"{name} {reached[0]} | {reached[1]} | | | | | | | |")
            continue
        (f_final, f_last), (b_final, b_last) = c["stats"]["float32"], c["stats"]["bfloat16"]
        lines.append(f"{name} {mean_std(f_final)} | {mean_std(b_final)} | "
                     f"{relative(b_final.mean(), f_final.mean())} | {mean_std(f_last)} | "
                     f"{mean_std(b_last)} | {relative(b_last.mean(), f_last.mean())} | "
                     f"{p_text(welch_p(b_last, f_last))} | {p_text(paired_t_p(b_last, f_last))} | "
                     f"{'yes' if loses(c) else 'no'} |")
    lines += ["", "## What each precision cost", "",
              "Training seconds per 1K env steps past the random phase (evaluations and "
              "compilation left out), per seed of a two-seed program, and the CPU kinds each "
              "precision's programs ran on (float32's: Table 1's). The ratio means a speed only "
              "where both name one and the same kind.", "",
              "| env | algo | float32 s / 1K steps | bfloat16 s / 1K steps | bf16 / float32 | "
              "float32's CPU kinds | bfloat16's CPU kinds |", "|---|---|---|---|---|---|---|"]
    for c in found:
        f32, b16 = (seconds_per_1k(c["rows"][p]) for p in ("float32", "bfloat16"))
        if math.isnan(b16):
            continue
        kinds = {p: ", ".join(dict.fromkeys(cpu_models(r) for r in c["records"][p]))
                 for p in ("float32", "bfloat16")}
        lines.append(f"| {c['env']} | {ALGO_NAMES[c['algo']]} | {f32:.1f} | {b16:.1f} | "
                     f"{b16 / f32:.2f}x | {kinds['float32']} | {kinds['bfloat16']} |")
    settled = verdict(found)
    lines += ["", "## Verdict", ""]
    if settled is None:
        left = [f"{c['env']} {ALGO_NAMES[c['algo']]}" for c in found if c["stats"] is None]
        lines.append(f"Not settled: {len(left)} of {len(found)} cells incomplete "
                     f"({', '.join(left)}). BF16_LEARNS_AS_WELL = None: `precision=auto` keeps "
                     "float32.")
    elif settled:
        lines.append("bfloat16 loses beyond noise in no cell. BF16_LEARNS_AS_WELL = True: "
                     "`precision=auto` picks bfloat16 where the probe measures it clearly faster.")
    else:
        lost = [f"{c['env']} {ALGO_NAMES[c['algo']]}" for c in found if loses(c)]
        lines.append(f"bfloat16 loses beyond noise on {', '.join(lost)}. BF16_LEARNS_AS_WELL = "
                     "False: `precision=auto` keeps float32 for learning runs.")
    return "\n".join(lines) + "\n"


def figure(found: list[dict], out: str) -> str | None:
    if not any(c["rows"]["bfloat16"] for c in found):
        return None
    plt, EngFormatter = pyplot()
    envs = precision_campaign.ENVS
    fig, axes = plt.subplots(1, len(envs), figsize=(4.8 * len(envs), 3.6), squeeze=False)
    colors = {("sac", "float32"): "tab:blue", ("sac", "bfloat16"): "tab:cyan",
              ("catsac", "float32"): "tab:red", ("catsac", "bfloat16"): "tab:purple"}
    for ax, env in zip(axes[0], envs, strict=True):
        for c in (c for c in found if c["env"] == env):
            for p, rows in c["rows"].items():
                if rows:
                    steps, values = series(rows, seeds=SEEDS, last_step=STEP)
                    band(ax, steps, values, f"{ALGO_NAMES[c['algo']]} {p} ({values.shape[0]} seeds)",
                         color=colors[c["algo"], p], ls="--" if p == "bfloat16" else "-")
        finish_panel(ax, f"{env} (Brax, mjx)", STEP, EngFormatter)
    axes[0][0].set_ylabel("evaluation return")
    fig.suptitle("bfloat16 vs float32 matmuls, same seeds, mean ± 1 std")
    fig.tight_layout()
    path = save_png(fig, out, "precision.png")
    plt.close(fig)
    return path


def report(results: str, table1_results: str = mujoco_campaign.RESULTS) -> list[str]:
    os.makedirs(results, exist_ok=True)
    found = cells(results, table1_results)
    body = text(found)  # made before any file is written: a failed report leaves the last one
    written = [write_text(os.path.join(results, "precision.md"), body)]
    path = figure(found, results)
    return written + ([path] if path else [])


def main(argv: list[str] | None = None) -> int:
    return report_command(argv, __doc__, {
        "--results": (precision_campaign.RESULTS, "the campaign's results directory"),
        "--table1": (mujoco_campaign.RESULTS, "the float32 Table 1 results"),
    }, lambda args: report(args.results, args.table1))


if __name__ == "__main__":
    sys.exit(main())
