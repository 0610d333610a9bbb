"""The Table 1 programs whose final policies the sim-to-sim table needs, trained again, with the
campaign runner (experiments/campaigns/campaign.py):

    python experiments/campaigns/sim_to_sim_campaign.py            # run, or continue (make sim-to-sim-runs)
    python experiments/campaigns/sim_to_sim_campaign.py --plan     # what is done, what is left
    python experiments/campaigns/sim_to_sim_campaign.py --commit --finish-by 12:45

Brax's Table 1 campaign (experiments/campaigns/mujoco_campaign.py) and Gymnasium's Hopper-v5 cells
(experiments/campaigns/gym_campaign.py) finished before campaigns published policies, and their
checkpoints are gone. These are those programs exactly: the same keys and the same pinned
`catsac_jax/` commits. Brax's ant is left out (27 observations against Ant-v5's 105: its
policies cannot cross). The results (metrics, summary, provenance and each seed's
`seed<k>.policy`) go to experiments/results/sim_to_sim/runs/, never over Table 1's; after each
finished program the campaign runs experiments/studies/sim_to_sim.py, which evaluates the new policies
and compares each re-run's evaluations with the committed Table 1 run's: a reproduction of
Table 1 on whatever machine the re-run gets. Run directories: ~/catsac_runs/sim_to_sim
($CATSAC_SIM_TO_SIM_RUNS). One campaign runs at a time (the shared lock): start it after the
Gymnasium campaign.
"""

from __future__ import annotations

import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import campaign, gym_campaign, mujoco_campaign

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RESULTS = os.path.join(REPO, "experiments", "results", "sim_to_sim")
RUNS = os.environ.get("CATSAC_SIM_TO_SIM_RUNS",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", "sim_to_sim"))
# The cheapest first, and both hoppers together (the first row complete in both directions):
# Brax's hopper ~50 min a program here, Gymnasium's 40-90.
ENVS = (("brax", "hopper"), ("gym", "gym/Hopper-v5"), ("brax", "walker2d"), ("brax", "halfcheetah"))
SOURCES = {"brax": mujoco_campaign, "gym": gym_campaign}


def _tasks(suite: str, env: str) -> list[campaign.Task]:
    """The Table 1 tasks of one env, in its campaign's order, to their full length."""
    source = SOURCES[suite]
    names = {r.name for algo in source.ALGOS for r in source.table1_runs(env, algo)}
    return [t for t in source.TASKS if t.run.name in names and t.until == t.run.total_steps]


TASKS = [task for suite, env in ENVS for task in _tasks(suite, env)]
REFERENCE = tuple((source.RESULTS, source.TASKS) for source in SOURCES.values())


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_SIM_TO_SIM_RUNS", "sim-to-sim-runs",
                                 "make sim-to-sim",
                                 os.path.join(REPO, "experiments", "studies", "sim_to_sim.py"),
                                 reference=REFERENCE)


if __name__ == "__main__":
    sys.exit(main())
