"""Does bfloat16 learn as well as float32? SAC and CAT-SAC in `precision=bfloat16` on Brax's
hopper and halfcheetah, seeds 0-3, 200K env steps, beside the float32 Table 1 cells of the
same seeds. With the campaign runner (experiments/campaigns/campaign.py: skipping, resuming,
provenance, stops, commits, --finish-by):

    python experiments/campaigns/precision_campaign.py            # run, or continue (make precision)
    python experiments/campaigns/precision_campaign.py --plan     # what is done, what is left
    python experiments/campaigns/precision_campaign.py --commit --finish-by 12:45

Every program is a Table 1 program (experiments/campaigns/mujoco_campaign.py: the same keys,
two seeds per program, the buffer as long as the run, pinned to the env's Table 1 code) with
`precision=bfloat16` added, so each bf16 seed is its float32 seed's experiment up to the
matmuls' rounding. Each trains in two stages, 100K and 200K, so that a session that stops
midway has committed its half. The verdict comes from the copied CSVs alone:
experiments/reports/precision_report.py (make precision-report), which runs after each
finished stage and decides what `precision=auto` may pick (catsac_jax/host/precision_probe.py
reads its verdict). Run directories: ~/catsac_runs/precision ($CATSAC_PRECISION_RUNS). One
campaign runs at a time (the shared lock).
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
RESULTS = os.path.join(REPO, "experiments", "results", "precision")
RUNS = os.environ.get("CATSAC_PRECISION_RUNS",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", "precision"))

# hopper first: CAT-SAC's bf16 check at 100K saw its larger drop there (-39%, p 0.74).
ENVS = ("hopper", "halfcheetah")
ALGOS = mujoco_campaign.ALGOS
STAGES = (100_000, mujoco_campaign.STEPS)
PRECISION = "precision=bfloat16"


def bf16_runs(env: str, algo: str) -> list[Run]:
    """The cell's programs in bfloat16: the Table 1 programs' keys and pinned code, plus
    `precision=bfloat16`, named <env>-<algo>-bf16-seeds<a>-<b>."""
    runs = []
    for run in mujoco_campaign.table1_runs(env, algo):
        seeds = run.name.rsplit("-seeds", 1)[1]
        runs.append(dataclasses.replace(run, name=f"{env}-{algo}-bf16-seeds{seeds}",
                                        keys=run.keys + (PRECISION,),
                                        code=mujoco_campaign.PINNED_CODE[env]))
    return runs


# Every cell's seeds 0-1 before any cell's seeds 2-3 (a partial campaign already has all four
# cells on two seeds), SAC beside CAT-SAC; each program in its stages.
TASKS = [Task(bf16_runs(env, algo)[half], until) for half in (0, 1) for env in ENVS
         for algo in ALGOS for until in STAGES]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_PRECISION_RUNS", "precision",
                                 "make precision-report",
                                 os.path.join(REPO, "experiments", "reports", "precision_report.py"),
                                 reference=((mujoco_campaign.RESULTS, mujoco_campaign.TASKS),))


if __name__ == "__main__":
    sys.exit(main())
