"""The Brax Table 1 programs trained again for their final policies (the sim-to-sim table's
Brax -> Gymnasium half), with the campaign runner (experiments/campaign.py):

    python experiments/brax_policies_campaign.py            # run, or continue (make brax-policies)
    python experiments/brax_policies_campaign.py --plan     # what is done, what is left
    python experiments/brax_policies_campaign.py --commit --finish-by 12:45

The Brax campaign (experiments/mujoco_campaign.py) ran before campaigns published policies, and
its checkpoints are gone. These are its hopper, walker2d and halfcheetah programs exactly: the
same keys and the same pinned `catsac_jax/` commits (ant is left out: Brax's ant has 27
observations, Gymnasium's Ant-v5 105, so its policies cannot cross). The results (metrics,
summary, provenance and each seed's `seed<k>.policy`) go to
experiments/results/sim_to_sim/brax_runs/, never over Table 1's; the report
(experiments/sim_to_sim.py --report) also compares each re-run's evaluations with the
committed Table 1 run's: a reproduction of Table 1 on whatever machine the re-run gets.
Run directories: ~/catsac_runs/brax_policies ($CATSAC_BRAX_POLICY_RUNS). One campaign runs at
a time (the shared lock): start it after the Gymnasium campaign.
"""

from __future__ import annotations

import os
import sys

import campaign  # a sibling script: experiments/ is on sys.path
import mujoco_campaign

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "experiments", "results", "sim_to_sim", "brax_runs")
RUNS = os.environ.get("CATSAC_BRAX_POLICY_RUNS",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", "brax_policies"))
ENVS = ("hopper", "walker2d", "halfcheetah")  # the cheapest first (hopper: ~50 min a program here)

TASKS = [task for env in ENVS for task in mujoco_campaign._env_tasks(env)
         if task.run.name in {r.name for algo in mujoco_campaign.ALGOS
                              for r in mujoco_campaign.table1_runs(env, algo)}]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_BRAX_POLICY_RUNS", "brax-policies",
                                 "make sim-to-sim-report",
                                 os.path.join(REPO, "experiments", "sim_to_sim.py"),
                                 reference=(mujoco_campaign.RESULTS, mujoco_campaign.TASKS))


if __name__ == "__main__":
    sys.exit(main())
