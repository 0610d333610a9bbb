"""The MuJoCo campaign (issue 12): the paper's Table 1 and Fig. 1 on Brax/MJX, and the SAC
baseline check against Brax's own SAC trainer. One resumable command runs all of it:

    python experiments/campaigns/mujoco_campaign.py          # run, or continue, what is left (make mujoco)
    python experiments/campaigns/mujoco_campaign.py --plan   # what is done, what is left, the estimate
    python experiments/campaigns/mujoco_campaign.py --commit   # also `git commit` each finished run's results
    python experiments/campaigns/mujoco_campaign.py --finish-by 12:45  # only what fits before, then stop

This module is the campaign's list of runs (`TASKS`, in order) and its paths; the runner is
experiments/campaigns/campaign.py. A task whose results are already in
experiments/results/mujoco/runs/ is skipped; a run whose run directory exists (under
~/catsac_runs/mujoco, or --runs / $CATSAC_RUNS) is resumed (`resume=`); otherwise it starts.
After every training segment the run's config.yaml, metrics.csv, summary.json and
campaign.json (each segment's command, git commit, machine, wall time and exit code) are
copied into the results, never its checkpoints. Ctrl-C or SIGTERM stops the current run at
the end of its chunk with a checkpoint (so a stop costs at most one chunk) and exits 130 / 143;
the next start continues it. Brax's SAC runs cannot resume: a stopped one starts again (its
seeds run at once, one process each, about 20 minutes in all). The figures and tables come
from the copied CSVs alone: `python experiments/reports/mujoco_report.py` (make mujoco-report), which
the campaign also runs after each finished program (and, with --commit, commits what it
wrote), so that the committed tables never lag the committed runs.
"""

from __future__ import annotations

import dataclasses
import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import campaign
from experiments.campaigns.campaign import REPO, BraxRun, Run, Task

RESULTS = os.path.join(REPO, "experiments", "results", "mujoco")
RUNS = os.environ.get("CATSAC_RUNS", os.path.join(os.path.expanduser("~"), "catsac_runs", "mujoco"))

ENVS = ("halfcheetah", "walker2d", "hopper", "ant")
ALGOS = ("sac", "catsac")
SEEDS = 4  # seeds 0-3 per cell
# ...trained as two programs of two seeds each, one seed per device: a program is the most an
# interruption can cost (about 1.5 h here for 200K steps; four seeds in one program took
# about 3 h, a whole session). Seed i of a K-seed program is the experiment of a 1-seed run
# with that seed (identical keys, initial networks and random-phase data), so the split
# changes which seeds share a program, not what each seed trains.
SEEDS_PER_PROGRAM = 2
STEPS = 200_000
BASELINE_ENV = "halfcheetah"
BASELINE_STEPS = 100_000
BASELINE_SEEDS = (0, 1, 2)


def _run(name: str, env: str, algo: str, first_seed: int, seeds: int, steps: int) -> Run:
    # buffer_size = total_steps is exact: a buffer never full samples only filled slots, so
    # its capacity changes no result (tests/test_mujoco_campaign.py), and it saves 4/5 of the
    # memory and checkpoint writes.
    keys = {"env": env, "backend": "mjx", "algo": algo, "seeds": seeds, "seed": first_seed,
            "buffer_size": STEPS}
    return Run(name, tuple(f"{k}={v}" for k, v in keys.items()), steps)


def table1_runs(env: str, algo: str) -> list[Run]:
    """The programs of one Table 1 cell: seeds 0-1 and 2-3."""
    return [_run(f"{env}-{algo}-seeds{s}-{s + SEEDS_PER_PROGRAM - 1}", env, algo, s,
                 SEEDS_PER_PROGRAM, STEPS) for s in range(0, SEEDS, SEEDS_PER_PROGRAM)]


# Our SAC on halfcheetah beside Brax's SAC (seeds 0-2 compared; the program has seed 3 too).
BASELINE = _run(f"baseline-sac-{BASELINE_ENV}", BASELINE_ENV, "sac", 0, 4, BASELINE_STEPS)
BRAX = BraxRun(f"brax-sac-{BASELINE_ENV}", BASELINE_ENV, BASELINE_SEEDS, BASELINE_STEPS)
# Brax's SAC fixes its target entropy at -0.5|A| (-3 here) where ours uses -|A|; at 100K the
# two differed by about the seed spread (ours 4555 +- 251, Brax 3181 +- 1291 over seeds
# 0-2), so ours also runs with Brax's target to tell the target apart from a defect.
BASELINE_TE3 = dataclasses.replace(BASELINE, name=f"{BASELINE.name}-te3",
                                   keys=BASELINE.keys + ("target_entropy=-3",))

# Issue 15: does precision=bfloat16 learn as float32 does? CAT-SAC (every network in bf16)
# on these envs, seeds 0-3, 100K steps, beside the first 100K steps of the same seeds' float32
# Table 1 runs (same keys but the precision: identical experiments up to the rounding). The
# issue asks for 3 seeds; a 4th costs nothing, since 3 runs on 2 devices are padded to 4.
BF16_ENVS = ("halfcheetah", "hopper")
BF16_STEPS = 100_000
BF16_SEEDS = (0, 1, 2, 3)


def bf16_run(env: str) -> Run:
    run = _run(f"{env}-catsac-bf16-seeds{BF16_SEEDS[0]}-{BF16_SEEDS[-1]}", env, "catsac",
               BF16_SEEDS[0], len(BF16_SEEDS), BF16_STEPS)
    return dataclasses.replace(run, keys=run.keys + ("precision=bfloat16",))


# Each env's programs are evaluated by one program, so that a cell's seeds and its bf16 check
# are measured alike. Since 2026-12-17 an evaluation ends after its last episode has ended
# (envs.evaluate): the same returns in exact arithmetic, but XLA compiles the new loop
# differently, so float32 rounds differently and a chaotic 1000-step rollout drifts (a trained
# halfcheetah's episodes moved by up to 476, their mean by 0.3%). halfcheetah's first
# programs were evaluated before that change, so its others train with that code too
# (halfcheetah never terminates: the early end would save nothing there). The other envs are
# pinned before their first program to the code as of 2026-12-17 (the early end included), so
# that no later change to catsac_jax/ can split a cell, its bf16 check or the ablations
# beside hopper's cell (ablations_campaign.py) between two versions: a change meant for them
# re-pins an env before its first program starts.
PINNED_CODE = {"halfcheetah": "3880e6bf4e0ac9de16696e2809ad354204d5ed8f",
               **dict.fromkeys(("walker2d", "hopper", "ant"),
                               "43bd9b055cff780593ab631376ce401dbd5bb6bb")}


def _env_tasks(env: str) -> list[Task]:
    """One env's Table 1 cell, SAC and CAT-SAC programs side by side (so that a partial
    campaign already pairs them), then its bf16 check if it has one."""
    cell = [Task(run, STEPS)
            for pair in zip(*(table1_runs(env, a) for a in ALGOS), strict=True) for run in pair]
    tasks = cell + ([Task(bf16_run(env), BF16_STEPS)] if env in BF16_ENVS else [])
    code = PINNED_CODE.get(env, "")
    return [dataclasses.replace(t, run=dataclasses.replace(t.run, code=code)) for t in tasks]


# The campaign, in order: the baseline check first, before the long runs; then each env.
TASKS = [
    Task(BASELINE, BASELINE_STEPS),
    Task(BRAX, BASELINE_STEPS),
    Task(BASELINE_TE3, BASELINE_STEPS),
    *(task for env in ENVS for task in _env_tasks(env)),
]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_RUNS", "mujoco", "make mujoco-report",
                                 os.path.join(REPO, "experiments", "reports", "mujoco_report.py"))


if __name__ == "__main__":
    sys.exit(main())
