"""experiments/sim_to_sim.py's bookkeeping and the re-run campaign's list (the evaluations
themselves: tests/test_evaluate.py)."""

import csv
import json
import os

import campaign
import gym_campaign
import mujoco_campaign
import sim_to_sim
import sim_to_sim_campaign


def test_the_reruns_are_table_1s_programs_exactly_but_brax_ant():
    rerun = {t.run.name: t for t in sim_to_sim_campaign.TASKS}
    table1 = {t.run.name: t for t in mujoco_campaign.TASKS + gym_campaign.TASKS if t.run.name in rerun}
    assert len(rerun) == len(table1) == 16  # (3 Brax envs + Gymnasium's Hopper) x 2 algos x 2 programs
    assert {name.split("-")[0] for name in rerun} == {"hopper", "Hopper", "walker2d", "halfcheetah"}
    assert all(rerun[n] == table1[n] for n in rerun)  # keys, steps and pinned commit
    assert all(t.until == t.run.total_steps for t in rerun.values())


def test_the_reruns_results_land_where_the_table_looks_for_them():
    for task in sim_to_sim_campaign.TASKS:
        where = os.path.dirname(campaign.results_dir(sim_to_sim_campaign.RESULTS, task.run))
        assert where == sim_to_sim.RERUNS
    assert sim_to_sim.RERUNS in sim_to_sim.POLICY_DIRS
    table1 = [os.path.join(c.RESULTS, "runs") for c in (mujoco_campaign, gym_campaign)]
    assert sim_to_sim.TABLE1 == table1 and sim_to_sim.RERUNS not in table1  # never over Table 1's


def _metrics(path, rows):
    os.makedirs(path)
    with open(os.path.join(path, "metrics.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["step", "seed", "eval_return"])
        writer.writeheader()
        writer.writerows({"step": s, "seed": k, "eval_return": r} for s, k, r in rows)


def test_the_reproduction_table_counts_identical_evaluations(tmp_path):
    table1, reruns = tmp_path / "table1", tmp_path / "reruns"
    _metrics(table1 / "hopper-sac-seeds0-1", [(1000, 0, "1.5"), (1000, 1, "2.0"), (2000, 0, "10.25"),
                                              (2000, 1, "20.0")])
    _metrics(reruns / "hopper-sac-seeds0-1", [(1000, 0, "1.5"), (1000, 1, "2.0"), (2000, 0, "10.25"),
                                              (2000, 1, "21.0")])
    _metrics(reruns / "walker2d-sac-seeds0-1", [(1000, 0, "3.0")])  # not finished: no summary
    (reruns / "hopper-sac-seeds0-1" / "summary.json").write_text(json.dumps({"step": 2000}))
    _metrics(tmp_path / "other" / "walker2d-sac-seeds0-1", [(1000, 0, "3.0")])  # another suite's
    lines = sim_to_sim.reproduction(str(reruns), [str(tmp_path / "other"), str(table1)])
    assert lines[-2] == "| hopper-sac-seeds0-1 | 3 of 4 | seed 0: 10.2 -> 10.2, seed 1: 20.0 -> 21.0 |"
    assert len([line for line in lines if line.startswith("| ") and "seeds" in line]) == 1
    assert sim_to_sim.reproduction(str(tmp_path / "none"), [str(table1)]) == []


def test_the_cells_without_policies_are_named():
    found = [dict(env="hopper", algo="sac", path="hopper/seed0.policy"),
             dict(env="gym/Hopper-v5", algo="catsac", path="gym/Hopper-v5/seed0.policy")]
    gaps = sim_to_sim.missing(found, {})
    assert "hopper sac" not in gaps and "gym/Hopper-v5 catsac" not in gaps
    assert "hopper catsac" in gaps and len(gaps) == 16 - 2
    # a pair whose policies the other suite refused (ant's 27 observations, Ant-v5's 105)
    # needs none: its cells are not named
    ant = dict(env="gym/Ant-v5", algo="sac", path="gym/Ant-v5/seed0.policy")
    refused = {"gym/Ant-v5/seed0.policy on ant": {"refused": "the sizes differ"}}
    gaps = sim_to_sim.missing(found + [ant], refused)
    assert not any("ant" in gap.lower() for gap in gaps) and len(gaps) == 16 - 2 - 4
    assert "ant sac" in sim_to_sim.missing(found + [ant], {})
    assert sim_to_sim.counterpart("walker2d") == "gym/Walker2d-v5"
    assert sim_to_sim.counterpart("gym/Ant-v5") == "ant"
