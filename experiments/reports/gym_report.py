"""Figures and tables of the Gymnasium campaign from its copied CSVs alone (no training):

    python experiments/reports/gym_report.py        # make gym-report

Reads experiments/results/gym/runs/ (what experiments/campaigns/gym_campaign.py copies there) and writes,
next to it, what experiments/reports/mujoco_report.py writes for Brax's tasks: table1.md (Table 1 with
the paper's numbers beside ours, CAT-SAC minus SAC seed by seed, each program's cost),
fig1_learning_curves.png and diagnostics.png. Cells not run yet are marked as such.
"""

from __future__ import annotations

import os
import sys

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments.campaigns import gym_campaign as campaign
from experiments.reports import suite_report

GYM = suite_report.Suite(
    "Gymnasium MuJoCo (v5)", tuple(campaign.ENVS), campaign.table1_runs, campaign.ENVS.get,
    lambda env: f"{campaign.short_name(env)} (Gymnasium)",
    "Paper: Table 1 of the CAT-SAC paper, on OpenAI Gym's MuJoCo tasks of its time (6 runs). "
    "Gymnasium's v5 tasks are their maintained successors: the same robots and reward terms, "
    "with some of the old versions' bugs fixed and MuJoCo's current C library instead of "
    "mujoco-py, so the numbers compare more closely than Brax's ports do, though not exactly.")


def report_files(results: str) -> list[str]:
    os.makedirs(results, exist_ok=True)
    text = suite_report.table1(results, GYM)  # made before anything is written
    return [suite_report.write_text(os.path.join(results, "table1.md"), text),
            *suite_report.suite_figures(results, results, GYM)]


def main(argv: list[str] | None = None) -> int:
    return suite_report.report_command(argv, __doc__, {
        "--results": (campaign.RESULTS, "the campaign's results directory"),
    }, lambda args: report_files(args.results))


if __name__ == "__main__":
    sys.exit(main())
