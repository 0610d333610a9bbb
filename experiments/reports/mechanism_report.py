"""The mechanism study's tables and figures from its copied CSVs alone (no training):

    python experiments/reports/mechanism_report.py        # make mechanism-report

Reads experiments/results/mechanism/runs/ (metrics.csv and each stage's danger-<step>.csv,
which experiments/campaigns/mechanism_campaign.py copies there) and Gymnasium's Table 1 runs in
experiments/results/gym/runs/, and writes into experiments/results/mechanism/:
- danger.md: per env, arm and step, pooled over the seeds (weighted by states): how the
  states spread over the curiosity levels and how many of each level's states lie within 10
  and 50 steps of a termination, in the policy's deterministic and sampling episodes and in
  the replay buffer, with the policy's entropy and temperature there; first a summary of the
  low levels (k <= 0) against the high ones (k >= +2);
- danger.csv: the same pooled rows, for other analyses;
- arms.md: each arm at 200K beside Table 1's SAC and CAT-SAC cells of its env, on the same
  seeds: the final evaluation and the mean of the last 10 per seed, the change, a Welch
  p-value and rliable's probability of improvement (its 95% stratified-bootstrap interval
  where it means something) against each, and, post hoc, the seeds a two-sample t-test would
  need to confirm the change seen against CAT-SAC;
- curves.png (each arm's learning curve beside Table 1's cells) and danger.png (per level,
  the share of states within 10 steps of a termination over the seed's base rate, averaged
  over the seeds, each arm at its latest table).
Arms and steps not run yet are marked, so the report can be drawn at any point.
"""

from __future__ import annotations

import math
import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np

from experiments.campaigns import campaign, gym_campaign
from experiments.campaigns import mechanism_campaign as mechanism
from experiments.reports import aggregate_stats, suite_report
from experiments.studies import mechanism_danger as danger

LABELS = {"catsac": "CAT-SAC (re-run)", "sacdiag": "SAC (diagnostic X-RND)",
          "rev": "CAT-SAC rev: h = H - k", "lambda2": "CAT-SAC lambda 2: h = min(H + 2k, H + K)",
          "lambda4": "CAT-SAC lambda 4: h = min(H + 4k, H + K)",
          "obsnorm": "CAT-SAC, X-RND on standardised obs"}
REFERENCE = {"sac": "Table 1 SAC", "catsac": "Table 1 CAT-SAC"}
LOW, HIGH = 0, 2  # the summary's "familiar" (k <= LOW) and "unfamiliar" (k >= HIGH) levels
STEP = mechanism.STAGES[-1]
SOURCE_SHORT = {"deterministic": "det.", "sampling": "sampling", "buffer": "buffer"}


# ---------------------------------------------------------------- danger tables

def danger_tables(results: str, run) -> dict[int, list[dict]]:
    """{step: rows} of a program's published danger tables."""
    out = os.path.join(results, "runs", run.name)
    tables = {}
    for step in mechanism.STAGES:
        path = os.path.join(out, f"danger-{step}.csv")
        if os.path.exists(path):
            tables[step] = danger.read_rows(path)
    return tables


def arm_tables(results: str, env: str, arm: str) -> dict[int, list[dict]]:
    """{step: rows of every seed} over the arm's programs; a step counts once every program
    that has a table has it (a half-run step would pool two seeds with four)."""
    per_program = [danger_tables(results, run) for run in mechanism.arm_runs(env, arm)]
    per_program = [t for t in per_program if t]
    steps = set.intersection(*(set(t) for t in per_program)) if per_program else set()
    return {step: [row for t in per_program for row in t[step]] for step in sorted(steps)}


def pooled(rows: list[dict]) -> dict[tuple[str, str], dict]:
    """{(source, level): pooled row} over the seeds, weighted by states (level as written,
    "all" included): states, share, within_<n>, entropy, alpha, seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["source"], row["level"]), []).append(row)
    totals = {src: sum(int(r["states"]) for r in g) for (src, lvl), g in groups.items() if lvl == "all"}
    out = {}
    for (source, level), group in groups.items():
        states = np.array([int(r["states"]) for r in group], float)

        def weighted(column, group=group, states=states):
            return float(np.sum(states * np.array([float(r[column]) for r in group])) / states.sum())

        out[(source, level)] = {"states": int(states.sum()), "share": states.sum() / totals[source],
                                **{f"within_{n}": weighted(f"within_{n}") for n in danger.NEAR},
                                "entropy": weighted("entropy"), "alpha": weighted("alpha"),
                                "seeds": len({r["seed"] for r in group})}
    return out


def band_of(pool: dict, source: str, keep) -> dict | None:
    """States, share and within_<n> of the levels `keep(k)` selects, pooled; None if none."""
    rows = [v for (src, lvl), v in pool.items() if src == source and lvl != "all" and keep(int(lvl))]
    states = sum(v["states"] for v in rows)
    if not states:
        return None
    return {"states": states, "share": sum(v["share"] for v in rows),
            **{f"within_{n}": sum(v["states"] * v[f"within_{n}"] for v in rows) / states
               for n in danger.NEAR}}


def pct(value: float) -> str:
    return f"{100 * value:.1f}%"


def lifts(rows: list[dict], source: str, keep) -> list[float]:
    """Per seed: how much more often a state at the levels `keep(k)` selects lies within 10
    steps of a termination than any state of that seed does (its base rate, at most 10 x its
    terminations over its states). Seeds without a termination or without such states give
    none. Per seed, so that neither a seed that falls more often nor one with more states
    outweighs the others when they are averaged."""
    ratios = []
    for seed in sorted({r["seed"] for r in rows}, key=int):
        pool = pooled([r for r in rows if r["seed"] == seed])
        base, band = pool.get((source, "all")), band_of(pool, source, keep)
        if base and band and base["within_10"] > 0:
            ratios.append(band["within_10"] / base["within_10"])
    return ratios


def lift_text(rows: list[dict], source: str) -> str:
    """The mean over the seeds of their k >= +HIGH lifts and their range ("—" if none)."""
    ratios = lifts(rows, source, lambda k: k >= HIGH)
    if not ratios:
        return "—"
    spread = f" ({min(ratios):.1f}-{max(ratios):.1f})" if len(ratios) > 1 else ""
    return f"{np.mean(ratios):.1f}x{spread}"


def summary_lines(results: str) -> list[str]:
    lines = [f"| env | arm | step | seeds | source | within 10: k <= {LOW} | k >= +{HIGH} | all "
             f"states | k >= +{HIGH} over all, per seed | share of states at k >= +{HIGH} |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for env, arms in mechanism.ENV_ARMS.items():
        for arm in arms:
            tables = arm_tables(results, env, arm)
            if not tables:
                lines.append(f"| {gym_campaign.short_name(env)} | {LABELS[arm]} | not run yet |"
                             + " |" * 7)
                continue
            for step, rows in tables.items():
                pool = pooled(rows)
                seeds = pool[(danger.SOURCES[0], "all")]["seeds"]
                for source in danger.SOURCES:
                    low = band_of(pool, source, lambda k: k <= LOW)
                    high = band_of(pool, source, lambda k: k >= HIGH)
                    cells = [gym_campaign.short_name(env), LABELS[arm], f"{step // 1000}K",
                             str(seeds), SOURCE_SHORT[source],
                             pct(low["within_10"]) if low else "—",
                             pct(high["within_10"]) if high else "—",
                             pct(pool[(source, "all")]["within_10"]), lift_text(rows, source),
                             pct(high["share"]) if high else "0.0%"]
                    lines.append("| " + " | ".join(cells) + " |")
    return lines


def detail_lines(env: str, arm: str, step: int, rows: list[dict]) -> list[str]:
    pool = pooled(rows)
    levels = sorted({int(lvl) for (_, lvl) in pool if lvl != "all"})
    head = " | ".join(f"{SOURCE_SHORT[s]}: share · ≤10 · ≤50" for s in danger.SOURCES)
    lines = [f"**{gym_campaign.short_name(env)}, {LABELS[arm]}, {step // 1000}K** "
             f"({pool[(danger.SOURCES[0], 'all')]['seeds']} seeds; entropy and alpha: sampling "
             "episodes)", "", f"| level | {head} | entropy | alpha |",
             "|---|" + "---|" * len(danger.SOURCES) + "---|---|"]
    for level in [*levels, "all"]:
        cells = []
        for source in danger.SOURCES:
            v = pool.get((source, str(level)))
            cells.append("—" if v is None else
                         f"{pct(v['share'])} · {pct(v['within_10'])} · {pct(v['within_50'])}")
        samp = pool.get(("sampling", str(level)))
        tail = ["—", "—"] if samp is None else [f"{samp['entropy']:.2f}", f"{samp['alpha']:.3g}"]
        name = level if level == "all" else f"{level:+d}"
        lines.append(f"| {name} | " + " | ".join(cells + tail) + " |")
    return lines + [""]


def danger_md(results: str) -> str:
    lines = ["# Where curiosity is high: the states before a termination?", "",
             "Each run's own curiosity model scores its states as the learner reads them at the "
             "checkpoint (z = (c - mu) / sigma, level k = clip(round(z), -K, K)); a state is "
             "within n steps of a termination when its episode ends by the env's `done` at most "
             "n steps later (not by the time limit). Sources: 30 deterministic and 30 sampling "
             "episodes per seed of the policy at that step, from the same starts, and the "
             "replay buffer's transitions (all of training so far, random phase included). "
             "Pooled over the seeds, each weighted by its states "
             "(experiments/studies/mechanism_danger.py; per seed in runs/*/danger-<step>.csv). "
             "A share within 10 steps scales with how often the policy falls: over all of a "
             "seed's states it is 10 x its terminations / its states (less where episodes end "
             "within 10 steps of their start; the base rate, column 'all states'), so a level's "
             "share is read against it; the summary's ratio of the "
             f"k >= +{HIGH} share to the base rate is taken per seed and averaged over the seeds "
             "(range in brackets), so that neither the seed that falls most nor the one with the "
             "most states sets it. HalfCheetah-v5 never terminates: its columns are 0% by "
             "construction.", "",
             "## Summary", "", *summary_lines(results), "", "## Per level", ""]
    for env, arms in mechanism.ENV_ARMS.items():
        lines += [f"### {gym_campaign.short_name(env)}", ""]
        for arm in arms:
            for step, rows in arm_tables(results, env, arm).items():
                lines += detail_lines(env, arm, step, rows)
    return "\n".join(lines).rstrip() + "\n"


def danger_csv(results: str) -> str:
    columns = ["env", "arm", "step", "source", "level", "seeds", "states", "share",
               *(f"within_{n}" for n in danger.NEAR), "entropy", "alpha"]
    lines = [",".join(columns)]
    for env, arms in mechanism.ENV_ARMS.items():
        for arm in arms:
            for step, rows in arm_tables(results, env, arm).items():
                pool = pooled(rows)
                for source in danger.SOURCES:
                    levels = sorted(int(lvl) for (src, lvl) in pool if src == source and lvl != "all")
                    for level in [*map(str, levels), "all"]:
                        v = pool[(source, level)]
                        values = [env, arm, step, source, level, v["seeds"], v["states"], v["share"],
                                  *(v[f"within_{n}"] for n in danger.NEAR), v["entropy"], v["alpha"]]
                        lines.append(",".join(f"{x:.6g}" if isinstance(x, float) else str(x)
                                              for x in values))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- returns

def arm_rows(results: str, env: str, arm: str) -> list[dict]:
    rows = []
    for run in mechanism.arm_runs(env, arm):
        loaded = suite_report.load(results, run)
        rows += loaded[0] if loaded else []
    return rows


def reference_rows(gym_results: str, env: str, algo: str) -> list[dict]:
    rows = []
    for run in mechanism.table1_reference(env)[algo]:
        loaded = suite_report.load(gym_results, run)
        rows += loaded[0] if loaded else []
    return rows


def _stats(rows: list[dict], label: str, seeds=None):
    """(final, last-10) per seed of the seeds (default: all) that reached 200K; None if none."""
    have = sorted({r["seed"] for r in rows if r["step"] >= STEP})
    have = [s for s in have if seeds is None or s in seeds]
    return suite_report.final_stats(rows, STEP, set(have), label) if have else None


def _seeds_at(rows: list[dict]) -> set[int]:
    return {r["seed"] for r in rows if r["step"] >= STEP}


def _versus(values, ref) -> list[str]:
    """Δ, Welch p and P(X > ref) of per-seed values against a reference's."""
    if ref is None:
        return ["", "", ""]
    return [suite_report.relative(np.mean(values), np.mean(ref)),
            suite_report.p_text(suite_report.welch_p(values, ref)),
            aggregate_stats.improvement_text(values, ref)]


def seeds_to_confirm(values, ref) -> str:
    """Seeds a side a two-sample t-test (alpha 0.05, power 0.8) needs to confirm a difference
    of the size seen, with the two sides' pooled std (each variance weighted by its degrees
    of freedom); post hoc: the difference and the spread are those of the seeds run."""
    values, ref = np.asarray(values, float), np.asarray(ref, float)
    if len(values) < 2 or len(ref) < 2:
        return ""
    pooled_var = (((len(values) - 1) * np.var(values, ddof=1) + (len(ref) - 1) * np.var(ref, ddof=1))
                  / (len(values) + len(ref) - 2))
    needed = aggregate_stats.seeds_needed(float(np.mean(values) - np.mean(ref)), math.sqrt(pooled_var))
    return "> 1000" if needed is None else str(needed)


def identical_evaluations(rows: list[dict], ref_rows: list[dict]) -> bool | None:
    """Whether every evaluation of `rows` is bitwise the reference's at the same seed and
    step (the diagnostic SAC's: its model acts on nothing); None where the reference lacks
    some of them (nothing to compare yet)."""
    def evaluations(rs):
        return {(r["seed"], r["step"]): r["eval_return"] for r in rs if r.get("eval_return", "") != ""}

    def same(a, b):
        return a == b or (math.isnan(a) and math.isnan(b))

    mine, ref = evaluations(rows), evaluations(ref_rows)
    if not mine or not set(mine) <= set(ref):
        return None
    return all(same(v, ref[k]) for k, v in mine.items())


NO_METHOD_CHANGE = ("catsac", "sacdiag")  # the re-run and the diagnostic SAC: no effect to confirm


def arms_md(results: str, gym_results: str) -> str:
    lines = ["# The arms at 200K beside Table 1", "",
             "Per arm: the seeds at 200K, the final evaluation (10 deterministic episodes) and each "
             f"seed's mean of its last {suite_report.LAST} evaluations (mean ± std over the "
             "seeds); against Table 1's SAC and CAT-SAC cells of the same env (Gymnasium, "
             "experiments/results/gym/), on the same seeds (seed i of an arm and of a cell start "
             "from the same networks and random-phase data, so an arm with 2 seeds so far is "
             "compared with the cell's same 2): the change of the last-10 mean, a two-sided "
             "Welch p-value and rliable's probability that a seed of the arm beats one of the "
             "cell, with its 95% stratified-bootstrap interval where both sides have "
             f"{aggregate_stats.MIN_INTERVAL_RUNS} or more seeds and the seed pairs do not all "
             "fall one way (else the number of pairs it counts: the percentile bootstrap cannot "
             "leave 0 or 1, "
             "and 2 seeds give it almost nothing to resample); and, post hoc, the seeds a side a "
             "two-sample t-test would need to confirm the change seen against CAT-SAC (power "
             "0.8, alpha 0.05, the two sides' pooled std; the effect and spread are themselves "
             "those of the few seeds run). The diagnostic SAC trains bitwise as SAC (its model "
             "acts on nothing): its row says whether every evaluation equals Table 1 SAC's. The "
             "arms ran on a later commit than Table 1 (the same method by default, but float32 "
             "rounds differently across code and CPU kinds), so the re-run CAT-SAC row shows how "
             "far a re-run of the same experiment lands; neither row has a change to confirm. "
             + suite_report.STD_NOTE, ""]
    for env, arms in mechanism.ENV_ARMS.items():
        ref_rows = {algo: reference_rows(gym_results, env, algo) for algo in REFERENCE}
        refs = {algo: _stats(ref_rows[algo], REFERENCE[algo]) for algo in REFERENCE}
        lines += [f"## {gym_campaign.short_name(env)}", "",
                  f"| arm | seeds | return @200K | last {suite_report.LAST} | Δ vs SAC | p | "
                  "P(> SAC) | Δ vs CAT-SAC | p | P(> CAT-SAC) | seeds to confirm (post hoc) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for algo in REFERENCE:  # the two cells, 4 seeds each, against each other
            if refs[algo] is None:
                status = suite_report.progress(ref_rows[algo], set(range(gym_campaign.SEEDS)))
                lines.append(f"| {REFERENCE[algo]} | {status} |" + " |" * 9)
                continue
            final, last = refs[algo]
            cells = [REFERENCE[algo], str(len(final)), suite_report.mean_std(final),
                     suite_report.mean_std(last)]
            for other in REFERENCE:
                cells += (["", "", ""] if other == algo or refs[other] is None
                          else _versus(last, refs[other][1]))
            lines.append("| " + " | ".join(cells + [""]) + " |")
        for arm in arms:
            rows, label = arm_rows(results, env, arm), LABELS[arm]
            gone = [f"{run.name} from step {record.get('first_nonfinite_step')}"
                    for run in mechanism.arm_runs(env, arm)
                    if (record := campaign.diverged(results, run))]
            if gone:  # an arm a program of which diverged has no 4 seeds at 200K to compare
                lines.append(f"| {label} | diverged: {', '.join(gone)} (non-finite values) |"
                             + " |" * 9)
                continue
            stats = _stats(rows, label)
            if stats is None:
                status = suite_report.progress(rows, set(range(gym_campaign.SEEDS)))
                lines.append(f"| {label} | {status} |" + " |" * 9)
                continue
            final, last = stats
            seeds = _seeds_at(rows)
            same = {algo: _stats(ref_rows[algo], REFERENCE[algo], seeds) for algo in REFERENCE}
            cells = [label, str(len(final)), suite_report.mean_std(final), suite_report.mean_std(last)]
            for algo in REFERENCE:
                if same[algo] is not None and len(same[algo][1]) != len(last):
                    same[algo] = None  # the cell lacks some of the arm's seeds
                if arm == "sacdiag" and algo == "sac":
                    equal = identical_evaluations(rows, ref_rows["sac"])
                    cells += [{True: "every evaluation equal", False: "evaluations differ",
                               None: "no Table 1 SAC evaluations to compare"}[equal], "", ""]
                else:
                    cells += _versus(last, None if same[algo] is None else same[algo][1])
            confirm = "" if arm in NO_METHOD_CHANGE or same["catsac"] is None else \
                seeds_to_confirm(last, same["catsac"][1])
            lines.append("| " + " | ".join(cells + [confirm]) + " |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------- figures

def figures(results: str, gym_results: str) -> list[str]:
    plt, EngFormatter = suite_report.pyplot()
    envs = list(mechanism.ENV_ARMS)
    colors = dict(zip(mechanism.ARMS, ("tab:red", "tab:blue", "tab:green", "tab:orange",
                                       "tab:brown", "tab:purple"), strict=True))
    written = []
    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.8))
    for ax, env in zip(axes, envs, strict=True):
        for algo, style in (("sac", dict(color="0.35", ls="--")), ("catsac", dict(color="0.6", ls=":"))):
            rows = reference_rows(gym_results, env, algo)
            if rows:
                steps, values = suite_report.series(rows)
                suite_report.band(ax, steps, values, f"{REFERENCE[algo]} ({values.shape[0]})", **style)
        for arm in mechanism.ENV_ARMS[env]:
            rows = arm_rows(results, env, arm)
            if rows:
                steps, values = suite_report.series(rows)
                suite_report.band(ax, steps, values, f"{LABELS[arm]} ({values.shape[0]})",
                                  color=colors[arm])
        suite_report.finish_panel(ax, gym_campaign.short_name(env), STEP, EngFormatter)
    axes[0].set_ylabel("evaluation return")
    fig.suptitle("The mechanism arms beside Table 1: mean ± 1 std over seeds")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, results, "curves.png"))
    plt.close(fig)

    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.6))
    for ax, env in zip(axes, envs, strict=True):
        tabled = False
        for arm in mechanism.ENV_ARMS[env]:
            tables = arm_tables(results, env, arm)
            if not tables:
                continue
            tabled = True
            step, rows = max(tables.items())
            pool, label = pooled(rows), f"{LABELS[arm]}, {step // 1000}K"
            for source, ls in (("deterministic", "-"), ("sampling", "--")):
                levels = sorted(int(lvl) for (src, lvl) in pool if src == source and lvl != "all")
                points = [(k, np.mean(r)) for k in levels
                          if (r := lifts(rows, source, lambda j, k=k: j == k))]
                if not points:  # no termination: no base rate to read a level against
                    continue
                ax.plot(*zip(*points, strict=True), ls=ls, marker="o", ms=3, color=colors[arm],
                        label=label)
                label = None  # one legend entry per arm
        if not tabled:
            suite_report.not_run_yet(ax)
        elif not ax.lines:
            ax.text(0.5, 0.5, "no terminations", transform=ax.transAxes, ha="center",
                    va="center", color="0.5", fontsize=11)
            ax.set_yticks([])
        else:
            ax.axhline(1.0, color="0.5", lw=0.8)
        ax.set_title(f"{gym_campaign.short_name(env)}: within 10 steps of a termination")
        ax.set_xlabel("curiosity level k (solid: deterministic, dashed: sampling)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    axes[0].set_ylabel("share of the level's states / base rate\n(mean over seeds)")
    fig.tight_layout()
    written.append(suite_report.save_png(fig, results, "danger.png"))
    plt.close(fig)
    return written


def report_files(results: str, gym_results: str) -> list[str]:
    os.makedirs(results, exist_ok=True)
    texts = {"danger.md": danger_md(results), "danger.csv": danger_csv(results),
             "arms.md": arms_md(results, gym_results)}  # made before anything is written
    written = [suite_report.write_text(os.path.join(results, name), text)
               for name, text in texts.items()]
    return written + figures(results, gym_results)


def main(argv: list[str] | None = None) -> int:
    return suite_report.report_command(argv, __doc__, {
        "--results": (mechanism.RESULTS, "the campaign's results directory"),
        "--gym-results": (gym_campaign.RESULTS, "Gymnasium's Table 1 results"),
    }, lambda args: report_files(args.results, args.gym_results))


if __name__ == "__main__":
    sys.exit(main())
