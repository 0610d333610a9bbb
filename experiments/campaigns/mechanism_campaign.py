"""The mechanism study: does CAT-SAC's curiosity mark the states just before a fall, and do the
changes that follow from that move the returns as it predicts? With the campaign runner
(experiments/campaigns/campaign.py: skipping, resuming, provenance, stops, commits, --finish-by):

    python experiments/campaigns/mechanism_campaign.py            # run, or continue (make mechanism)
    python experiments/campaigns/mechanism_campaign.py --plan     # what is done, what is left
    python experiments/campaigns/mechanism_campaign.py --commit --finish-by 12:45

Every program is a Gymnasium Table 1 program (experiments/campaigns/gym_campaign.py: the paper's Table 2
settings, float32, 200K env steps, seeds 0-1 and 2-3 as two programs, buffer as long as the
run) with one arm's keys: CAT-SAC as it is; SAC with a diagnostic X-RND model that acts on
nothing (`curiosity=xrnd`: SAC bitwise unchanged, its states scored); `rev=true` (h = H - k);
`level_scale` 2 and 4 (h = min(H + lambda k, H + K)); `curiosity_obs_norm=true` (X-RND on standardised
observations). Each program trains in three stages, to 50K, 100K and 200K steps, and after
each stage experiments/studies/mechanism_danger.py scores its checkpoint (its own policy's
deterministic and sampling episodes, and its replay buffer) into danger-<step>.csv, published
with the results in experiments/results/mechanism/runs/. The tables and the verdict come
from the copied CSVs alone: experiments/reports/mechanism_report.py (make mechanism-report), which
runs after each finished program. Run directories: ~/catsac_runs/mechanism
($CATSAC_MECHANISM_RUNS). One campaign runs at a time (the shared lock).
"""

from __future__ import annotations

import dataclasses
import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import campaign, gym_campaign

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
Run, Task = campaign.Run, campaign.Task
RESULTS = os.path.join(REPO, "experiments", "results", "mechanism")
RUNS = os.environ.get("CATSAC_MECHANISM_RUNS",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", "mechanism"))
DANGER = os.path.join(REPO, "experiments", "studies", "mechanism_danger.py")

# {arm: its keys in place of Table 1's `algo=`}; each arm is one change to CAT-SAC but the
# diagnostic SAC, which is Table 1's SAC with its states scored.
ARMS = {
    "catsac": ("algo=catsac",),
    "sacdiag": ("algo=sac", "curiosity=xrnd"),
    "rev": ("algo=catsac", "rev=true"),
    "lambda2": ("algo=catsac", "level_scale=2"),
    "lambda4": ("algo=catsac", "level_scale=4"),
    "obsnorm": ("algo=catsac", "curiosity_obs_norm=true"),
}
# Each env's arms, in campaign order: Walker2d-v5 first (CAT-SAC's one loss beyond noise),
# Hopper-v5 (a falling task where the pilot saw the clearest danger signal), HalfCheetah-v5
# (never terminates: the control).
ENV_ARMS = {
    "gym/Walker2d-v5": ("catsac", "sacdiag", "rev", "lambda2", "obsnorm", "lambda4"),
    "gym/Hopper-v5": ("catsac", "rev", "lambda2", "obsnorm"),
    "gym/HalfCheetah-v5": ("catsac", "lambda2", "rev"),
}
STAGES = (50_000, 100_000, 200_000)  # each stage's checkpoint gets its danger table
# The code of the commit that added the arms' keys (defaults bitwise the Table 1 code's
# method; SAC with the diagnostic model bitwise SAC): no later change splits an arm.
CODE = "44a000527db3e1d257498d328988d29e99bdf1f2"
# level_scale's arms: the commit that caps their targets at the paper's highest, H~ + K
# (docs/algorithm.md). Uncapped, lambda = 2 diverged on Walker2d-v5: results/mechanism/uncapped/.
CAPPED_CODE = "c6a84a56fda8596857d5489eb01a1f995f8036ce"
ARM_CODE = {"lambda2": CAPPED_CODE, "lambda4": CAPPED_CODE}


def arm_runs(env: str, arm: str) -> list[Run]:
    """The arm's programs on `env`, seeds 0-1 and 2-3: the Gymnasium Table 1 CAT-SAC program's
    keys with the arm's instead of `algo=`, pinned to the arm's code (CODE but for ARM_CODE)."""
    runs = []
    for run in gym_campaign.table1_runs(env, "catsac"):
        keys = tuple(k for k in run.keys if not k.startswith("algo=")) + ARMS[arm]
        seeds = run.name.rsplit("-seeds", 1)[1]
        runs.append(dataclasses.replace(
            run, name=f"{gym_campaign.short_name(env)}-{arm}-seeds{seeds}", keys=keys,
            code=ARM_CODE.get(arm, CODE)))
    return runs


def table1_reference(env: str) -> dict[str, list[Run]]:
    """The Gymnasium Table 1 cells each arm is compared with: SAC and CAT-SAC of its env."""
    return {algo: gym_campaign.table1_runs(env, algo) for algo in gym_campaign.ALGOS}


# Every arm's seeds 0-1 before any arm's seeds 2-3, so that a partial campaign already has each
# arm on two seeds; each program in its three stages.
TASKS = [Task(arm_runs(env, arm)[half], until) for half in (0, 1)
         for env, arms in ENV_ARMS.items() for arm in arms for until in STAGES]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_MECHANISM_RUNS", "mechanism",
                                 "make mechanism-report",
                                 os.path.join(REPO, "experiments", "reports", "mechanism_report.py"),
                                 reference=((gym_campaign.RESULTS, gym_campaign.TASKS),),
                                 analyses=((DANGER, "danger"),))


if __name__ == "__main__":
    sys.exit(main())
