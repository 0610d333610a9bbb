"""The ablation campaign (issue 17): which part of CAT-SAC matters (the paper's Fig. 3, 4) and
whether it helps where rewards are sparse (Fig. 5, and two DeepMind Control sparse tasks). One
resumable command runs all of it, with the MuJoCo campaign's runner (same skipping, resuming,
provenance, stops and commits; experiments/campaigns/campaign.py):

    python experiments/campaigns/ablations_campaign.py            # run, or continue (make ablations)
    python experiments/campaigns/ablations_campaign.py --plan     # what is done, what is left
    python experiments/campaigns/ablations_campaign.py --commit   # also `git commit` each finished run
    python experiments/campaigns/ablations_campaign.py --finish-by 12:45  # only what fits, then stop

Results go to experiments/results/ablations/runs/, run directories to ~/catsac_runs/ablations
(--runs / $CATSAC_ABLATION_RUNS). The full method's and SAC's hopper runs are Table 1's (same
keys, same seeds), read from experiments/results/mujoco/runs/: they are not run again. Start
it once the Table 1 campaign is complete (`make campaigns` runs the two in order): only one
campaign runs at a time (both hold ~/catsac_runs/campaign.lock, or $CATSAC_CAMPAIGN_LOCK,
while they run: a second is refused). The figures and tables come from the copied CSVs
alone: experiments/reports/ablations_report.py.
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

RESULTS = os.path.join(REPO, "experiments", "results", "ablations")
RUNS = os.environ.get("CATSAC_ABLATION_RUNS",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", "ablations"))

# Fig. 3 and 4 on hopper (the paper's ablation env), 4 seeds, 200K steps, float32: each arm's
# keys are Table 1's CAT-SAC or SAC keys plus these.
ABLATION_ENV = "hopper"
ABLATIONS = {
    # Fig. 4a-b: the temperature table and the curiosity model.
    "real": ("catsac", ("temperature=real",)),
    "rnd": ("catsac", ("curiosity=rnd",)),
    "icm": ("catsac", ("curiosity=icm",)),
    "rev": ("catsac", ("rev=true",)),
    # Fig. 3: X-RND's beta (0.1 in the full method) and margin (10), one varied at a time,
    # each as a vmapped sweep of two grid points (one program per seed: `_sweep_runs`).
    "beta": ("catsac", ("sweep.beta=0,0.5",)),
    "margin": ("catsac", ("sweep.margin=1,30",)),
    # Fig. 4c-d: intrinsic-reward baselines.
    "bonus-rnd": ("sac", ("bonus=rnd",)),
    "bonus-icm": ("sac", ("bonus=icm",)),
}
FIGURES = {"fig4ab": ("real", "rnd", "icm", "rev"), "fig3": ("beta", "margin"),
           "fig4cd": ("bonus-rnd", "bonus-icm")}

# Sparse rewards (Fig. 5): the same four arms on every task, 4 seeds, SPARSE_STEPS each, with
# Table 2's MuJoCo values (the paper's BipedalWalker ones, 16 hidden units, batch 128, m 0.3,
# are for a Box2D task; these are MuJoCo tasks like Table 1's).
SPARSE_ARMS = {"sac": ("sac", ()), "catsac": ("catsac", ()),
               "bonus-rnd": ("sac", ("bonus=rnd",)), "bonus-icm": ("sac", ("bonus=icm",))}
SPARSE_STEPS = 100_000
# The anchor task on halfcheetah: it never terminates, so a random policy's drift sets how
# hard the first anchor is to find (experiments/results/ablations/anchors.md measures it).
ANCHOR_ENV = "halfcheetah"
ANCHOR_INTERVALS = {"mild": 1.0, "hard": 4.0}
DMC_SPARSE = ("CartpoleSwingupSparse", "BallInCup")
# Every run trains with the catsac_jax/ that Table 1's hopper cell trains with (its full
# method and SAC are compared with the hopper arms), the sparse tasks too: one version of the
# trainer for the whole campaign, whatever the checkout holds when it runs.
CODE = mujoco_campaign.PINNED_CODE[ABLATION_ENV]


def _arm_runs(env: str, tag: str, algo: str, extra: tuple[str, ...], steps: int) -> list[Run]:
    """An arm's programs (seeds 0-1 and 2-3): Table 1's keys for `algo` plus `extra`."""
    runs = []
    for run in mujoco_campaign.table1_runs(env, algo):
        seeds = run.name.rsplit("-seeds", 1)[1]
        runs.append(dataclasses.replace(run, name=f"{tag}-seeds{seeds}", keys=run.keys + extra,
                                        total_steps=steps, code=CODE))
    return runs


def _sweep_runs(env: str, tag: str, algo: str, extra: tuple[str, ...], steps: int) -> list[Run]:
    """A sweep arm's programs: one seed each, its grid points vmapped. A sweep of 2 points
    over 2 seeds would be twice a Table 1 program's work (~5 h here: more than a session, so
    a fresh machine at every session would never finish it); 2 points x 1 seed is one run per
    core, as a Table 1 program is. Seed s trains as in any other program (`loop.seed_keys`)."""
    runs = []
    for seed in range(mujoco_campaign.SEEDS):
        run = mujoco_campaign._run(f"{tag}-seed{seed}", env, algo, seed, 1, steps)
        runs.append(dataclasses.replace(run, keys=run.keys + extra, code=CODE))
    return runs


def ablation_runs(arm: str) -> list[Run]:
    algo, extra = ABLATIONS[arm]
    make = _sweep_runs if any(k.startswith("sweep.") for k in extra) else _arm_runs
    return make(ABLATION_ENV, f"{ABLATION_ENV}-{arm}", algo, extra, mujoco_campaign.STEPS)


def sparse_tasks() -> dict[str, str]:
    """{task tag: env key} of the sparse tasks, in campaign order."""
    tasks = {f"{ANCHOR_ENV}-anchors-{level}": ANCHOR_ENV for level in ANCHOR_INTERVALS}
    tasks.update({f"dmc-{name}": f"dmc/{name}" for name in DMC_SPARSE})
    return tasks


def sparse_runs(task: str, arm: str) -> list[Run]:
    env = sparse_tasks()[task]
    algo, extra = SPARSE_ARMS[arm]
    if "-anchors-" in task:
        extra += ("reward=anchors", f"anchor_interval={ANCHOR_INTERVALS[task.rsplit('-', 1)[1]]}")
    return _arm_runs(env, f"{task}-{arm}", algo, extra, SPARSE_STEPS)


def _paired(groups: list[list[Run]]) -> list[Task]:
    """Every arm's first program (seeds 0-1, or seed 0 of a sweep) before any arm's second,
    and so on, so that a partial campaign already compares every arm on the same seeds."""
    return [Task(run, run.total_steps) for program in zip(*groups, strict=True) for run in program]


TASKS = [
    *(task for arms in FIGURES.values() for task in _paired([ablation_runs(a) for a in arms])),
    *(task for name in sparse_tasks() for task in _paired([sparse_runs(name, a) for a in SPARSE_ARMS])),
]


def main(argv: list[str] | None = None) -> int:
    return campaign.command_line(sys.argv[1:] if argv is None else argv, __doc__, TASKS, RESULTS,
                                 RUNS, "$CATSAC_ABLATION_RUNS", "ablations", "make ablations-report",
                                 os.path.join(REPO, "experiments", "reports", "ablations_report.py"),
                                 reference=((mujoco_campaign.RESULTS, mujoco_campaign.TASKS),))


if __name__ == "__main__":
    sys.exit(main())
