"""experiments/studies/sim_to_sim.py's bookkeeping and the re-run campaign's list (the evaluations
themselves: tests/test_evaluate.py)."""

import csv
import json
import os

from experiments.campaigns import campaign, gym_campaign, mujoco_campaign, sim_to_sim_campaign
from experiments.studies import sim_to_sim

# Written out, not derived from the campaigns' lists: what the re-runs must be.
RERUN_NAMES = {f"{env}-{algo}-seeds{seeds}" for env in ("hopper", "walker2d", "halfcheetah", "Hopper-v5")
               for algo in ("sac", "catsac") for seeds in ("0-1", "2-3")}
PINNED = {"halfcheetah": "3880e6bf4e0ac9de16696e2809ad354204d5ed8f",
          "hopper": "43bd9b055cff780593ab631376ce401dbd5bb6bb",
          "walker2d": "43bd9b055cff780593ab631376ce401dbd5bb6bb",
          "Hopper-v5": "1f180a973d27c471b48c840556a6fca8d89f68bb"}


def test_the_reruns_are_table_1s_programs_exactly_but_brax_ant():
    names = [t.run.name for t in sim_to_sim_campaign.TASKS]
    assert len(names) == len(set(names)) == 16 and set(names) == RERUN_NAMES  # none twice
    for task in sim_to_sim_campaign.TASKS:
        assert task.run.code == PINNED[task.run.name.rsplit("-", 3)[0]], task.run.name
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
    assert sim_to_sim.replication(str(tmp_path / "none"), [str(table1)]) == []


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


def _finished(path, rows):
    _metrics(path, rows)
    (path / "summary.json").write_text(json.dumps({"step": rows[-1][0]}))


def test_the_replication_tables_compare_table_1s_cells_with_the_reruns(tmp_path):
    table1, reruns = tmp_path / "table1", tmp_path / "reruns"
    finals = {  # program: {seed: (Table 1's final, the re-run's)}
        "hopper-sac-seeds0-1": {0: (100.0, 110.0), 1: (300.0, 250.0)},
        "hopper-sac-seeds2-3": {2: (200.0, 200.0), 3: (400.0, 440.0)},
        "hopper-catsac-seeds0-1": {0: (150.0, 90.0), 1: (250.0, 330.0)},
        "Hopper-v5-sac-seeds0-1": {0: (10.0, 30.0), 1: (20.0, 20.0)},
    }
    for program, seeds in finals.items():
        for where, i in ((table1, 0), (reruns, 1)):
            _finished(where / program, [(1000, k, "5.0") for k in seeds]
                      + [(2000, k, str(v[i])) for k, v in seeds.items()])
    lines = sim_to_sim.replication(str(reruns), [str(table1)])
    rows = [line for line in lines if line.startswith("| hopper |") or line.startswith("| Hopper-v5 |")]
    # the cells, Brax's tasks first: hopper SAC's 4 seeds (Table 1 100, 300, 200, 400: mean
    # 250, population std sqrt(12500) = 111.8; re-runs 110, 250, 200, 440: 250 and 120.6)
    assert rows[0].startswith("| hopper | SAC | 4 | 250.0 ± 111.8 | 250.0 ± 120.6 | 1.000 |")
    assert rows[1].startswith("| hopper | CAT-SAC | 2 | 200.0 ± 50.0 | 210.0 ± 120.0 | ")
    assert rows[2].startswith("| Hopper-v5 | SAC | 2 | 15.0 ± 5.0 | 25.0 ± 5.0 | ")
    assert len(rows) == 3  # hopper's CAT-SAC covers seeds 0-1 only: no Δ row for it yet
    assert not any(line.startswith("| task | seeds | Δ") for line in lines)
    # gaps to the same seed's Table 1 final: 10, 50, 0, 40; 60, 80; 20, 0 (mean 32.5); to the
    # other seeds' of the cell: 12 gaps of hopper SAC summing to 2040, 160 + 180, 10 + 10
    # (mean 2400 / 16 = 150); about the cell means (Table 1 -150, 50, -50, 150; -50, 50; -5, 5,
    # re-runs -140, 0, -50, 190; -120, 120; 5, -5) r = 0.924
    assert ("Over these 8 seeds, a re-run's final return lies on average 32 from the same seed's "
            "in Table 1 and 150 from the other seeds' of its cell; about each cell's means, Table "
            "1's finals and the re-runs' correlate at r = 0.92.") in lines
    # once CAT-SAC's seeds 2-3 are in, the Δ of the means: Table 1 SAC 250, CAT-SAC 150, 250,
    # 150, 400: 237.5 (-5%); re-runs SAC 250, CAT-SAC 90, 330, 250, 380: 262.5 (+5%)
    seeds = {2: (150.0, 250.0), 3: (400.0, 380.0)}
    for where, i in ((table1, 0), (reruns, 1)):
        _finished(where / "hopper-catsac-seeds2-3", [(2000, k, str(v[i])) for k, v in seeds.items()])
    lines = sim_to_sim.replication(str(reruns), [str(table1)])
    delta = [line for line in lines if line.startswith("| hopper | 4 |")]
    assert len(delta) == 1 and delta[0].startswith("| hopper | 4 | -5% (p ") and "| +5% (p " in delta[0]
