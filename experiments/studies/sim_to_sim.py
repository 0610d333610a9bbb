"""Sim-to-sim: the Table 1 campaigns' final policies evaluated in the other suite's simulator.

A policy trained on Brax's `hopper` (MJX) runs on Gymnasium's `Hopper-v5` (MuJoCo's C library)
and back, where the observation and action sizes match: how much of its return survives the
change of simulator. Each policy (`seed<k>.policy`, which the campaigns publish beside a
finished run's metrics) is evaluated on its own env and on the other suite's task, 100
deterministic episodes each, the same episode starts for every policy (`eval_seed` 0), in one
compiled program per (task, algorithm, env) through `catsac_jax.evaluate`.

The evaluations are kept in experiments/results/sim_to_sim/evaluations.json (each with the
SHA-256 of its policy file), so a second run evaluates only what is new and the table is a
function of that file. The Gymnasium campaign (experiments/campaigns/gym_campaign.py) runs this script
after each finished program:

    python experiments/studies/sim_to_sim.py            # evaluate what is new, then write the table
    python experiments/studies/sim_to_sim.py --report   # the table from the kept evaluations only

Brax's Table 1 campaign and Gymnasium's Hopper-v5 cells ran before policies were published:
those programs (but Brax's ant) are trained again for them by experiments/campaigns/sim_to_sim_campaign.py,
which runs this script after each finished program (and the table then also says how the
re-runs compare with Table 1's runs).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import re
import statistics
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.reports import suite_report

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESULTS = os.path.join(REPO, "experiments", "results")
OUT = os.path.join(RESULTS, "sim_to_sim")
EVALUATIONS = os.path.join(OUT, "evaluations.json")
# Each suite's Table 1 programs (experiments/campaigns/mujoco_campaign.py and gym_campaign.py)
TABLE1 = [os.path.join(RESULTS, "mujoco", "runs"), os.path.join(RESULTS, "gym", "runs")]
RERUNS = os.path.join(OUT, "runs")  # those trained again for their policies: sim_to_sim_campaign.py
POLICY_DIRS = [*TABLE1, RERUNS]  # where the published policies are
# Brax's task -> Gymnasium's (both directions are evaluated)
TASKS = {"hopper": "gym/Hopper-v5", "walker2d": "gym/Walker2d-v5",
         "halfcheetah": "gym/HalfCheetah-v5", "ant": "gym/Ant-v5"}
EPISODES = 100
EVAL_SEED = 0
PROGRAM = re.compile(r"^(?P<task>[A-Za-z0-9]+(-v\d+)?)-(?P<algo>sac|catsac)-seeds\d+-\d+$")  # Table 1 cells


def counterpart(env: str) -> str:
    return TASKS[env] if env in TASKS else {g: b for b, g in TASKS.items()}[env]


def policy_files(dirs: list[str] = POLICY_DIRS) -> list[dict]:
    """Every Table 1 program's published policy: {program, path (relative to the repository),
    env, algo, seed, sha256}."""
    from catsac_jax import policy

    found = []
    for runs in dirs:
        for program in sorted(os.listdir(runs)) if os.path.isdir(runs) else []:
            if not PROGRAM.match(program):
                continue
            for name in sorted(os.listdir(os.path.join(runs, program))):
                if not name.endswith(".policy"):
                    continue
                path = os.path.join(runs, program, name)
                info, _ = policy.read_exported(path)  # ValueError (one line) for a damaged file
                if info["env"] not in TASKS and info["env"] not in TASKS.values():
                    continue  # no counterpart
                with open(path, "rb") as fh:
                    digest = hashlib.sha256(fh.read()).hexdigest()
                found.append(dict(program=program, path=os.path.relpath(path, REPO),
                                  env=info["env"], algo=info["algo"], seed=info["seed"], sha256=digest))
    return found


def _load(path: str) -> dict:
    if not os.path.exists(path):
        return {}
    with open(path) as fh:
        return json.load(fh)


def _save(path: str, evaluations: dict) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".incomplete", "w") as fh:
        json.dump(dict(sorted(evaluations.items())), fh, indent=1, sort_keys=True)
        fh.write("\n")
    os.replace(path + ".incomplete", path)


def evaluate_new(found: list[dict], evaluations: dict, path: str = EVALUATIONS,
                 episodes: int = EPISODES) -> dict:
    """Evaluate each policy on its env and its counterpart where that is not kept yet (or its
    file changed); saves after every program, so that a stop loses one program at most."""
    from catsac_jax import evaluate
    from catsac_jax.config import ConfigError

    groups: dict[tuple[str, str, str], list[dict]] = {}
    for p in found:
        for target in (p["env"], counterpart(p["env"])):
            kept = evaluations.get(f"{p['path']} on {target}")
            if kept is None or kept["sha256"] != p["sha256"] or kept["episodes"] != episodes:
                groups.setdefault((p["env"], p["algo"], target), []).append(p)
    for (env, algo, target), members in sorted(groups.items()):
        print(f"{algo} on {env}: {len(members)} policies on {target} ...", flush=True)
        try:
            policies = evaluate.from_files([os.path.join(REPO, p["path"]) for p in members])
            report = evaluate.evaluate(policies, {"episodes": episodes, "eval_seed": EVAL_SEED,
                                                  "env": target})
            results = [{"return": r["return"], "length": r["length"]} for r in report["runs"]]
        except ConfigError as err:
            if "the sizes differ" not in str(err):  # kept only for what no retry can change
                raise
            results = [{"refused": str(err)}] * len(members)  # ant: 27 observations, Ant-v5 105
        for p, result in zip(members, results, strict=True):
            evaluations[f"{p['path']} on {target}"] = dict(
                sha256=p["sha256"], episodes=episodes, eval_seed=EVAL_SEED, **result)
        _save(path, evaluations)
    return evaluations


def table(found: list[dict], evaluations: dict) -> list[str]:
    """One row per (trained suite, task, algorithm): the seeds' mean returns (over 100
    episodes each) in their own simulator and in the other, and the share that survives."""
    lines = ["| trained on | evaluated on | algo | seeds | return, own simulator | return, other "
             "simulator | retained | episode length own / other |",
             "|---|---|---|---|---|---|---|---|"]
    cells: dict[tuple[str, str], list[dict]] = {}
    for p in found:
        cells.setdefault((p["env"], p["algo"]), []).append(p)
    for (env, algo), members in sorted(cells.items(), key=lambda kv: (kv[0][0].startswith("gym/"), kv[0])):
        other = counterpart(env)
        own = [evaluations.get(f"{p['path']} on {env}") for p in members]
        there = [evaluations.get(f"{p['path']} on {other}") for p in members]
        if any(e is None for e in own + there):
            lines.append(f"| {env} | {other} | {algo} | {len(members)} | not evaluated yet | | | |")
            continue
        if "refused" in there[0]:
            reason = there[0]["refused"].split(": the sizes differ")[0]
            own_text = suite_report.mean_std([e["return"]["mean"] for e in own])
            lines.append(f"| {env} | {other} | {algo} | {len(members)} | {own_text} | "
                         f"not comparable: {reason} | | |")
            continue
        own_r = [e["return"]["mean"] for e in own]
        there_r = [e["return"]["mean"] for e in there]
        own_mean = statistics.mean(own_r)
        retained = statistics.mean(there_r) / own_mean if own_mean else float("nan")
        lengths = (f"{statistics.mean(e['length']['mean'] for e in own):.0f} / "
                   f"{statistics.mean(e['length']['mean'] for e in there):.0f}")
        lines.append(f"| {env} | {other} | {algo} | {len(members)} | {suite_report.mean_std(own_r)} | "
                     f"{suite_report.mean_std(there_r)} | {retained:.0%} | {lengths} |")
    return lines


def missing(found: list[dict], evaluations: dict) -> list[str]:
    """The Table 1 cells without published policies (their runs finished before the campaigns
    exported policies, or have not run yet), but for the tasks whose policies cannot cross
    (some policy of the pair was refused by the other suite's env: the sizes differ)."""
    have = {(p["env"], p["algo"]) for p in found}
    refused = {p["env"] for p in found
               if "refused" in evaluations.get(f"{p['path']} on {counterpart(p['env'])}", {})}
    out = []
    for brax, gym in TASKS.items():
        if refused & {brax, gym}:
            continue
        for env in (brax, gym):
            for algo in ("sac", "catsac"):
                if (env, algo) not in have:
                    out.append(f"{env} {algo}")
    return out


def _eval_returns(path: str) -> dict[tuple[int, int], str]:
    """{(step, seed): eval_return as written} of a metrics.csv."""
    with open(path, newline="") as fh:
        return {(int(r["step"]), int(r["seed"])): r["eval_return"] for r in csv.DictReader(fh)}


def _finished_reruns(reruns: str, table1: list[str]) -> list[tuple[str, str, str]]:
    """(program, its re-run's metrics.csv, Table 1's) for each finished re-run whose Table 1
    program (of the same name, in one of the `table1` directories) is committed."""
    pairs = []
    for program in sorted(os.listdir(reruns)) if os.path.isdir(reruns) else []:
        theirs = next((path for path in (os.path.join(d, program, "metrics.csv") for d in table1)
                       if os.path.exists(path)), None)
        if os.path.exists(os.path.join(reruns, program, "summary.json")) and theirs:
            pairs.append((program, os.path.join(reruns, program, "metrics.csv"), theirs))
    return pairs


def _finals(returns: dict[tuple[int, int], str]) -> dict[int, float]:
    """{seed: eval_return at the last step}."""
    last = max(step for step, _ in returns)
    return {seed: float(r) for (step, seed), r in returns.items() if step == last}


def reproduction(reruns: str = RERUNS, table1: list[str] = TABLE1) -> list[str]:
    """Each finished re-run against the committed Table 1 program of the same name: how many
    evaluations have the same bits, and the final returns side by side."""
    lines = []
    for program, mine, theirs in _finished_reruns(reruns, table1):
        a, b = _eval_returns(mine), _eval_returns(theirs)
        same = sum(a[k] == b.get(k) for k in a)
        new, old = _finals(a), _finals(b)
        finals = ", ".join(f"seed {seed}: {old[seed]:.1f} -> {new[seed]:.1f}"
                           for seed in sorted(new) if seed in old)
        lines.append(f"| {program} | {same} of {len(a)} | {finals} |")
    if not lines:
        return []
    return ["## Table 1's programs trained again", "",
            "The re-runs that give the policies Table 1's campaigns did not publish "
            "(experiments/campaigns/sim_to_sim_campaign.py: the same keys and pinned commits as Table 1's) "
            "against the committed Table 1 runs: the "
            "evaluations whose `eval_return` has the same bits, and the final returns (Table 1 -> "
            "re-run). Bits can differ between CPU kinds (XLA compiles for the vector units it "
            "finds), and a chaotic 1000-step rollout then drifts.", "",
            "| program | same evaluations | final eval_return |", "|---|---|---|", *lines, ""]


def replication(reruns: str = RERUNS, table1: list[str] = TABLE1) -> list[str]:
    """Table 1's cells as the finished re-runs give them, beside Table 1's own runs of the same
    seeds: each cell's final return, and CAT-SAC's change over SAC where both algorithms'
    re-runs of a task cover the same seeds, each with its Welch p."""
    cells: dict[tuple[str, str], dict[int, tuple[float, float]]] = {}
    for program, mine, theirs in _finished_reruns(reruns, table1):
        match = PROGRAM.match(program)
        new, old = _finals(_eval_returns(mine)), _finals(_eval_returns(theirs))
        cell = cells.setdefault((match["task"], match["algo"]), {})
        cell.update({seed: (old[seed], new[seed]) for seed in new if seed in old})
    if not cells:
        return []
    rows, deltas = [], []
    for task in sorted({task for task, _ in cells}, key=lambda t: (t[0].isupper(), t)):
        for algo in ("sac", "catsac"):
            if (task, algo) not in cells:
                continue
            seeds = cells[task, algo]
            old, new = ([seeds[k][i] for k in sorted(seeds)] for i in (0, 1))
            rows.append(f"| {task} | {suite_report.ALGO_NAMES[algo]} | {len(seeds)} | "
                        f"{suite_report.mean_std(old)} | {suite_report.mean_std(new)} | "
                        f"{suite_report.p_text(suite_report.welch_p(old, new))} |")
        sac, cat = cells.get((task, "sac")), cells.get((task, "catsac"))
        if sac and cat and set(sac) == set(cat):
            texts = []
            for i in (0, 1):  # Table 1's runs, then the re-runs
                a, b = [sac[k][i] for k in sorted(sac)], [cat[k][i] for k in sorted(cat)]
                texts.append(f"{suite_report.relative(statistics.mean(b), statistics.mean(a))} "
                             f"(p {suite_report.p_text(suite_report.welch_p(a, b))})")
            deltas.append(f"| {task} | {len(sac)} | {texts[0]} | {texts[1]} |")
    lines = ["### Table 1's cells from the re-runs", "",
             "The same seeds' final evaluation (200K steps) in Table 1's runs and in the re-runs "
             "(mean ± std over the seeds; p: Welch's t-test, Table 1's seeds against the re-runs'). "
             "A re-run starts from the same keys, so the same initial parameters and episode "
             "starts: the two sets of seeds are not independent samples to pool; how far a seed "
             "ends from its Table 1 run says how little of its result the keys fix. "
             + suite_report.STD_NOTE, "",
             "| task | algo | seeds | Table 1 | re-run | p |", "|---|---|---|---|---|---|", *rows, ""]
    lines += _seed_memory(cells)
    if deltas:
        lines += ["CAT-SAC's change over SAC at 200K (Δ of the means; p: Welch's t-test over the "
                  "seeds), where both algorithms' re-runs cover the same seeds:", "",
                  "| task | seeds | Δ, Table 1 | Δ, re-runs |", "|---|---|---|---|", *deltas, ""]
    return lines


def _seed_memory(cells: dict[tuple[str, str], dict[int, tuple[float, float]]]) -> list[str]:
    """How much of a seed's Table 1 final its re-run keeps: the mean gap to its own Table 1
    final against the mean gap to the other seeds' of its cell, and the correlation of Table 1's
    and the re-runs' finals about each cell's means."""
    own, others, table1, rerun = [], [], [], []
    for seeds in cells.values():
        if len(seeds) < 2:
            continue
        old_mean = statistics.mean(v[0] for v in seeds.values())
        new_mean = statistics.mean(v[1] for v in seeds.values())
        for k, (old, new) in seeds.items():
            own.append(abs(new - old))
            others += [abs(new - seeds[j][0]) for j in seeds if j != k]
            table1.append(old - old_mean)
            rerun.append(new - new_mean)
    if len(own) < 3:
        return []
    r = statistics.correlation(table1, rerun)
    return [f"Over these {len(own)} seeds, a re-run's final return lies on average "
            f"{statistics.mean(own):.0f} from the same seed's in Table 1 and "
            f"{statistics.mean(others):.0f} from the other seeds' of its cell; about each cell's "
            f"means, Table 1's finals and the re-runs' correlate at r = {r:.2f}.", ""]


def write_report(found: list[dict], evaluations: dict, out: str = OUT) -> str:
    lines = ["# Sim-to-sim: each suite's Table 1 policies in the other suite's simulator", "",
             "Brax's MuJoCo ports (MJX) and Gymnasium's MuJoCo tasks (MuJoCo's C library) differ in "
             "their XMLs, integrators, contacts, observations and healthy ranges. Each final policy of "
             f"the two Table 1 campaigns is evaluated on its own task and on the other suite's, {EPISODES} "
             f"deterministic episodes each, the same starts for every policy (eval_seed {EVAL_SEED}); "
             "returns are the mean over seeds (± std) of each seed's mean over its episodes; "
             "retained is the other simulator's mean over the own one's. `python "
             "experiments/studies/sim_to_sim.py` (`make sim-to-sim`) evaluates what is new and rewrites this "
             "file from `evaluations.json`.", "", *table(found, evaluations), ""]
    gaps = missing(found, evaluations)
    if gaps:
        lines += ["Cells without published policies yet (finished before the campaigns published "
                  "policies, or not run yet): " + ", ".join(gaps) + ".", ""]
    lines += reproduction() + replication()
    path = os.path.join(out, "README.md")
    os.makedirs(out, exist_ok=True)
    with open(path + ".incomplete", "w") as fh:
        fh.write("\n".join(lines))
    os.replace(path + ".incomplete", path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", action="store_true", help="no evaluation: the table from the kept ones")
    parser.add_argument("--results", help="passed by the campaign runner after a finished "
                        "program (ignored: the policies are read from their fixed places, "
                        "POLICY_DIRS)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from catsac_jax import enable_compilation_cache
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()
    enable_compilation_cache()
    from catsac_jax.config import ConfigError

    try:
        found = policy_files()
        evaluations = _load(EVALUATIONS)
        if not args.report:
            evaluations = evaluate_new(found, evaluations)
    except (ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {write_report(found, evaluations)}")
    if os.path.exists(EVALUATIONS):
        print(f"wrote {EVALUATIONS}")  # what the table is drawn from: committed with it
    return 0


if __name__ == "__main__":
    sys.exit(main())
