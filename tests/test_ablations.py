"""The ablation campaign (experiments/campaigns/ablations_campaign.py): its task list (valid keys, the
full method not run again, paired seeds), the one-campaign-at-a-time lock; and its report
(experiments/reports/ablations_report.py) on synthetic results with known values."""

import csv
import fcntl
import json
import os

import numpy as np
import pytest
from scipy import stats

from catsac_jax import envs
from catsac_jax.config import resolve, runs
from catsac_jax.host import cli
from experiments.campaigns import ablations_campaign as ablations
from experiments.campaigns import campaign, mujoco_campaign
from experiments.reports import ablations_report as report

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _keys(run):
    return dict(k.split("=", 1) for k in run.keys)


def _arm(run):
    return run.name.rsplit("-seed", 1)[0]


def _seeds(run):
    cfg, _ = cli.parse_args(list(run.keys))
    return list(range(cfg.seed, cfg.seed + cfg.seeds))


def test_every_run_is_a_valid_config_and_each_arm_has_seeds_0_to_3_two_runs_a_program():
    """Two runs a program, one per core, as in Table 1: 2 seeds, or a sweep's 2 grid points
    of one seed (2 x 2 would take more than a session)."""
    names = [task.run.name for task in ablations.TASKS]
    assert len(names) == len(set(names))
    arms = {}
    for task in ablations.TASKS:
        cfg, _ = cli.parse_args(list(task.run.keys) + [f"total_steps={task.until}"])
        cfg = resolve(cfg)
        envs.check(cfg.env, cfg.backend, cfg.reward)
        assert task.until == task.run.total_steps and runs(cfg) == 2
        assert cfg.seeds == (1 if cfg.sweep else 2)
        arms.setdefault(_arm(task.run), []).extend(_seeds(task.run))
    assert all(sorted(seeds) == [0, 1, 2, 3] for seeds in arms.values())
    # the code of Table 1's hopper cell, which the hopper arms are compared with
    assert {task.run.code for task in ablations.TASKS} == {mujoco_campaign.PINNED_CODE["hopper"]}
    assert len(arms) == len(ablations.ABLATIONS) + len(ablations.sparse_tasks()) * len(ablations.SPARSE_ARMS)


def test_ablations_are_table1_keys_plus_the_arm_and_never_table1_runs():
    table1 = {frozenset(task.run.keys) for task in mujoco_campaign.TASKS if task.run.kind == "ours"}
    for task in ablations.TASKS:
        assert frozenset(task.run.keys) not in table1  # the full method and SAC are reused
    for arm, (algo, extra) in ablations.ABLATIONS.items():
        base = mujoco_campaign.table1_runs("hopper", algo)[0]
        for run in ablations.ablation_runs(arm):  # Table 1's keys (but the seeds), then the arm's
            assert run.keys[-len(extra):] == extra and run.total_steps == mujoco_campaign.STEPS
            ours, table1 = (dict(k.split("=", 1) for k in keys if not k.startswith("seed"))
                            for keys in (run.keys[:-len(extra)], base.keys))
            assert ours == table1
    sparse = ablations.sparse_runs("halfcheetah-anchors-hard", "catsac")[0]
    assert _keys(sparse)["reward"] == "anchors"
    assert float(_keys(sparse)["anchor_interval"]) == ablations.ANCHOR_INTERVALS["hard"]
    assert _keys(ablations.sparse_runs("dmc-BallInCup", "bonus-icm")[1])["env"] == "dmc/BallInCup"


def test_every_arm_of_a_group_has_its_first_seeds_before_any_has_the_next():
    tasks = ablations.TASKS
    groups = [[f"{ablations.ABLATION_ENV}-{a}" for a in arms] for arms in ablations.FIGURES.values()]
    groups += [[f"{t}-{a}" for a in ablations.SPARSE_ARMS] for t in ablations.sparse_tasks()]
    for group in groups:
        at = [i for i, task in enumerate(tasks) if _arm(task.run) in group]
        assert at == list(range(at[0], at[0] + len(at)))  # the group's programs run together
        # ... in rounds of one program per arm, each round on the same seeds
        rounds = [[tasks[i].run for i in at[r:r + len(group)]] for r in range(0, len(at), len(group))]
        for programs in rounds:
            assert sorted(_arm(run) for run in programs) == sorted(group)
            assert len({tuple(_seeds(run)) for run in programs}) == 1


def test_a_second_campaign_is_refused_while_one_runs(tmp_path, capsys):
    runs = tmp_path / "runs"
    with open(tmp_path / campaign.LOCK_FILE, "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running campaign holds it
        task = ablations.TASKS[0]
        code = campaign.Campaign([task], str(tmp_path / "results"), str(runs)).run()
    assert code == 1 and "another campaign is running" in capsys.readouterr().out
    assert not runs.exists() and not (tmp_path / "results").exists()


# ---------------------------------------------------------------- the report

STEPS = [1000] + list(range(191_000, 200_001, 1000))  # the last 10 evaluations: 191K..200K


def _value(offset, seed, step):
    return offset + 10.0 * seed + step / 1000.0


def _write(results, run, offsets, seeds, steps):
    """A copied run: `offsets` {None: offset} or {(key, value): offset} per sweep point."""
    out = campaign.results_dir(results, run)
    os.makedirs(out)
    point_keys = sorted({point[0] for point in offsets if point})
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["step", "seed", *point_keys, "eval_return",
                                                "env_steps_per_s"])
        writer.writeheader()
        for step in steps:
            for point, offset in offsets.items():
                for seed in seeds:
                    row = {"step": step, "seed": seed, "eval_return": repr(_value(offset, seed, step)),
                           "env_steps_per_s": "20.0"}
                    if point:
                        row[point[0]] = repr(point[1])
                    writer.writerow(row)
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump({"step": max(steps)}, fh)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    results, mujoco = str(root / "ablations"), str(root / "mujoco")
    halves = (range(2), range(2, 4))
    for algo, offset in (("catsac", 100.0), ("sac", 0.0)):  # Table 1's hopper cells
        for run, seeds in zip(mujoco_campaign.table1_runs("hopper", algo), halves, strict=True):
            _write(mujoco, run, {None: offset}, seeds, STEPS)
    for run, seeds in zip(ablations.ablation_runs("real"), halves, strict=True):
        _write(results, run, {None: 120.0}, seeds, STEPS)
    for run in ablations.ablation_runs("beta"):  # a program per seed
        _write(results, run, {("beta", 0.0): 90.0, ("beta", 0.5): 130.0}, _seeds(run), STEPS)
    # rnd: only seeds 0-1, half way; the sparse tasks: CAT-SAC on the mild anchors only
    _write(results, ablations.ablation_runs("rnd")[0], {None: 100.0}, range(2), [1000, 50_000])
    for run, seeds in zip(ablations.sparse_runs("halfcheetah-anchors-mild", "catsac"), halves, strict=True):
        _write(results, run, {None: -150.0}, seeds, [1000] + list(range(91_000, 100_001, 1000)))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(report.aggregate_stats, "REPS", 200)  # the bootstrap's cost, not its logic
        written = report.write_report(results, mujoco)
    return results, written


def _row(text, label):
    return next(line for line in text.splitlines() if line.startswith(f"| {label} |")).split(" | ")


def test_ablation_rows_match_a_hand_computation(made):
    results, _ = made
    text = open(os.path.join(results, "ablations.md")).read()
    full = np.array([300.0 + 10 * s for s in range(4)])  # 100 + 10 seed + 200
    for label, offset in (("CAT-SAC real (interpolated levels)", 120.0), ("SAC", 0.0),
                          ("CAT-SAC beta=0", 90.0), ("CAT-SAC beta=0.5", 130.0)):
        arm = full - 100.0 + offset
        cells = _row(text, label)
        assert cells[1] == "4" and cells[2] == f"{arm.mean():.1f} ± {arm.std():.1f}"
        assert cells[3] == f"{(arm.mean() - full.mean()) / full.mean():+.0%}"
        assert cells[4] == f"{stats.ttest_ind(arm, full, equal_var=False).pvalue:.3f}"
        last = arm - 200.0 + 195.5  # each seed's mean over 191K..200K
        assert cells[5] == f"{last.mean():.1f} ± {last.std():.1f}"
    assert _row(text, "CAT-SAC (full)")[2] == f"{full.mean():.1f} ± {full.std():.1f}"
    # P(arm > full) on the last-10 means: seed i of an arm d above the full method's is
    # 10 (i - j) + d above its seed j; of the 16 pairs, +20 wins 13 and ties 2 (14 / 16),
    # -10 wins 3 and ties 3, +30 wins 15 and ties 1, -100 wins none
    for label, wins in (("CAT-SAC real (interpolated levels)", 14), ("CAT-SAC beta=0", 4.5),
                        ("CAT-SAC beta=0.5", 15.5), ("SAC", 0)):
        cell = _row(text, label)[8].rstrip(" |")
        if wins == 0:  # every pair one way: no interval (it could not leave 0), the pair count
            assert cell == "0.00 (16 pairs)"
            continue
        point, low, high = (float(v) for v in cell.replace("[", "").replace("]", "").replace(",", "").split())
        assert f"{point:.2f}" == f"{wins / 16:.2f}" and low <= point <= high
    assert _row(text, "CAT-SAC (full)")[8].strip(" |") == ""
    assert _row(text, "CAT-SAC with RND curiosity")[1] == "at 50K (2 of 4 seeds run)"
    assert _row(text, "CAT-SAC rev (h = H~ - k)")[1] == "not run yet"


def test_sparse_table_and_every_figure(made):
    results, written = made
    text = open(os.path.join(results, "sparse.md")).read()
    mild = text.split("## halfcheetah-anchors-mild")[1].split("##")[0]
    cells = _row(mild, "CAT-SAC (full)")
    arm = np.array([-150.0 + 10 * s + 100 for s in range(4)])
    assert cells[1] == "4" and cells[2] == f"{arm.mean():.1f} ± {arm.std():.1f}"
    assert _row(mild, "SAC")[1] == "not run yet"
    names = sorted(os.path.basename(p) for p in written)
    assert names == ["ablations.md", "fig3.png", "fig4ab.png", "fig4cd.png", "fig5.png", "sparse.md"]
    for path in written:
        if path.endswith(".png"):
            assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(path) > 10_000


def test_a_p_value_without_spread_on_either_side_reads_n_a():
    # a sparse task where every seed of both arms scores 0: scipy's Welch p is NaN
    rows = [{"step": step, "seed": seed, "eval_return": 0.0}
            for step in range(91_000, 100_001, 1000) for seed in range(4)]
    lines = report.table([("CAT-SAC (full)", rows), ("SAC", rows)], 100_000)
    cells = _row("\n".join(lines), "SAC")
    assert cells[2] == "0.0 ± 0.0" and cells[3] == "n/a" and cells[4] == "n/a"
    assert cells[6] == "n/a" and cells[7] == "n/a |"
