"""Table 1 on the paper's own benchmark: Gymnasium's MuJoCo tasks (v5, `env=gym/<id>`), with
the campaign runner (same skipping, resuming, provenance, stops, commits and
--finish-by; experiments/campaigns/campaign.py):

    python experiments/campaigns/gym_campaign.py            # run, or continue, whatever is left (make gym)
    python experiments/campaigns/gym_campaign.py --plan     # what is done, what is left, the estimated time
    python experiments/campaigns/gym_campaign.py --commit   # also `git commit` each finished program
    python experiments/campaigns/gym_campaign.py --finish-by 12:45  # only what fits, then stop

The runs are Table 1's on Brax (experiments/results/mujoco/) but the env: SAC and CAT-SAC at
the defaults (the paper's Table 2), float32, 200K env steps, seeds 0-3 as two programs of two
seeds, SAC's and CAT-SAC's seed s sharing initial networks and random-phase data. Results go
to experiments/results/gym/runs/, run directories to ~/catsac_runs/gym (--runs /
$CATSAC_GYM_RUNS). Only one campaign runs at a time (all hold ~/catsac_runs/campaign.lock).
The tables and figures come from the copied CSVs alone: experiments/reports/gym_report.py
(make gym-report), which runs after each finished program, and then experiments/studies/sim_to_sim.py
(make sim-to-sim: the program's published policies on Brax's task) and
experiments/reports/pooled_report.py (make pooled-report: the verdict over both suites).
"""

from __future__ import annotations

import dataclasses
import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import campaign, mujoco_campaign

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
Run, Task = campaign.Run, campaign.Task

RESULTS = os.path.join(REPO, "experiments", "results", "gym")
RUNS = os.environ.get("CATSAC_GYM_RUNS", os.path.join(os.path.expanduser("~"), "catsac_runs", "gym"))

# {env key: the Brax task (and the paper's Table 1 row) it stands beside}, in campaign order:
# hopper first, the paper's largest gain and the task of the SBX baseline check.
ENVS = {"gym/Hopper-v5": "hopper", "gym/Walker2d-v5": "walker2d",
        "gym/HalfCheetah-v5": "halfcheetah", "gym/Ant-v5": "ant"}
ALGOS, SEEDS, SEEDS_PER_PROGRAM, STEPS = (mujoco_campaign.ALGOS, mujoco_campaign.SEEDS,
                                          mujoco_campaign.SEEDS_PER_PROGRAM, mujoco_campaign.STEPS)
# Every program trains with catsac_jax/ as of this commit, whatever the checkout holds when it
# runs, so that no later change splits a cell between two versions of the trainer (the gym/
# family as its SAC baseline check against SBX ran it: experiments/results/gym/README.md).
CODE = "1f180a973d27c471b48c840556a6fca8d89f68bb"


def short_name(env: str) -> str:
    """A program name's env part: the Gymnasium id without its family prefix ("Hopper-v5")."""
    return env.split("/", 1)[1]


def table1_runs(env: str, algo: str) -> list[Run]:
    """The programs of one cell, seeds 0-1 and 2-3: the Brax campaign's keys (buffer as long
    as the run) with the Gymnasium env and its own (default) backend."""
    runs = []
    for run in mujoco_campaign.table1_runs(ENVS[env], algo):
        keys = tuple(f"env={env}" if k.startswith("env=") else k for k in run.keys
                     if not k.startswith("backend="))
        seeds = run.name.rsplit("-seeds", 1)[1]
        runs.append(dataclasses.replace(run, name=f"{short_name(env)}-{algo}-seeds{seeds}",
                                        keys=keys, code=CODE))
    return runs


# One env's cell after another, its SAC and CAT-SAC programs side by side (so that a partial
# campaign already pairs them).
TASKS = [Task(run, STEPS) for env in ENVS
         for pair in zip(*(table1_runs(env, a) for a in ALGOS), strict=True) for run in pair]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_GYM_RUNS", "gym", "make gym-report",
                                 os.path.join(REPO, "experiments", "reports", "gym_report.py"),
                                 reference=((mujoco_campaign.RESULTS, mujoco_campaign.TASKS),),
                                 # each cell's policies on Brax's task as soon as they exist,
                                 # and the verdict over both suites
                                 more_reports=((os.path.join(REPO, "experiments", "studies", "sim_to_sim.py"),
                                                "make sim-to-sim", "--results"),
                                               (os.path.join(REPO, "experiments", "reports",
                                                             "pooled_report.py"),
                                                "make pooled-report", "--gym-results")))


if __name__ == "__main__":
    sys.exit(main())
