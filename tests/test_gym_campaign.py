"""The Gymnasium campaign (experiments/campaigns/gym_campaign.py: its list of runs), its report
(experiments/reports/gym_report.py), the pooled statistics (experiments/reports/aggregate_stats.py against
rliable and hand computations) and the report over both suites (experiments/reports/pooled_report.py)
on synthetic results with known values."""

import csv
import json
import os
import subprocess

import numpy as np
import pytest

from catsac_jax import gym_tasks, rundir
from catsac_jax.config import Config
from catsac_jax.host import cli
from experiments.campaigns import campaign, gym_campaign, mujoco_campaign
from experiments.reports import aggregate_stats as stats
from experiments.reports import gym_report, pooled_report

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = [1000, 100_000] + list(range(191_000, 200_001, 1000))


# ---------------------------------------------------------------- the list of runs

def test_programs_are_brax_table1_keys_with_the_gymnasium_env():
    """Same keys as the Brax campaign's programs but the env (and the Brax-only backend):
    the two suites' cells differ in their env alone."""
    names, seeds = [], {}
    for task in gym_campaign.TASKS:
        run = task.run
        env = dict(k.split("=", 1) for k in run.keys)["env"]
        brax = next(r for r in mujoco_campaign.table1_runs(gym_campaign.ENVS[env],
                                                           dict(k.split("=", 1) for k in run.keys)["algo"])
                    if r.name.endswith(run.name.rsplit("-", 1)[1]))
        assert set(brax.keys) - set(run.keys) == {f"env={gym_campaign.ENVS[env]}", "backend=mjx"}
        assert set(run.keys) - set(brax.keys) == {f"env={env}"}
        cfg, _ = cli.parse_args(list(run.keys))  # valid trainer keys
        assert gym_tasks.task_id(cfg.env) in gym_tasks.mujoco_ids()
        assert (cfg.buffer_size, cfg.seeds, cfg.precision, cfg.episode_length) == (
            200_000, 2, "float32", None)
        assert task.until == run.total_steps == 200_000 and run.code == gym_campaign.CODE
        assert "/" not in run.name
        names.append(run.name)
        seeds.setdefault((cfg.env, cfg.algo), []).extend(range(cfg.seed, cfg.seed + cfg.seeds))
    assert len(names) == len(set(names)) == 4 * 2 * 2
    assert set(seeds) == {(e, a) for e in gym_campaign.ENVS for a in ("sac", "catsac")}
    assert all(sorted(s) == [0, 1, 2, 3] for s in seeds.values())
    # each env's SAC and CAT-SAC programs side by side, hopper's first
    assert names[:4] == ["Hopper-v5-sac-seeds0-1", "Hopper-v5-catsac-seeds0-1",
                         "Hopper-v5-sac-seeds2-3", "Hopper-v5-catsac-seeds2-3"]


def test_the_pinned_commit_holds_the_gym_family():
    code = gym_campaign.CODE
    if campaign._git("rev-parse", "--is-shallow-repository") == "true":
        # A shallow clone lacks the history: fetch the one commit (as the campaign would need).
        fetched = subprocess.run(["git", "fetch", "--quiet", "--depth=1", "origin", code],
                                 cwd=REPO, capture_output=True)
        if fetched.returncode != 0:
            pytest.skip(f"a shallow clone without commit {code[:7]}, and origin did not give it")
    assert campaign._git("rev-parse", "--verify", "--quiet", f"{code}^{{commit}}") == code
    subprocess.run(["git", "cat-file", "-e", f"{code}:catsac_jax/gym_envs.py"], cwd=REPO, check=True)


# ---------------------------------------------------------------- synthetic results

def _write(results, run, values, steps=STEPS):
    """A copied run whose seed s evaluates to values[s] at every step."""
    out = campaign.results_dir(results, run)
    os.makedirs(out)
    keys = dict(k.split("=", 1) for k in run.keys)
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["step", "seed", "eval_return", "env_steps_per_s",
                                                "level_0", "alpha_level_0", "entropy",
                                                "target_entropy"])
        writer.writeheader()
        for step in steps:
            for seed, value in values.items():
                writer.writerow({"step": step, "seed": seed, "eval_return": repr(float(value)),
                                 "env_steps_per_s": "20.0", "level_0": "1.0",
                                 "alpha_level_0": "0.5", "entropy": "-3.0", "target_entropy": "-3.0"})
    with open(os.path.join(out, "config.yaml"), "w") as fh:
        fh.write(rundir.config_yaml(Config(env=keys["env"], algo=keys["algo"], buffer_size=200_000)))
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump({"step": max(steps)}, fh)
    with open(os.path.join(out, "campaign.json"), "w") as fh:
        json.dump({"wall_s": 3600.0, "commits": ["abcdef0123"],
                   "segments": [{"machine": {"cpu": "EPYC"}}]}, fh)


# SAC's seed s scores BASE x SPREAD[s] on every task, CAT-SAC 1.2 times as much.
SPREAD = np.array([0.85, 0.95, 1.05, 1.15])
BASES = {"halfcheetah": 4000.0, "walker2d": 1500.0, "hopper": 2000.0, "ant": 1000.0,
         "gym/Hopper-v5": 3000.0}


def _write_cell(results, runs, base):
    for run, seeds in zip(runs, ((0, 1), (2, 3)), strict=True):
        _write(results, run, {s: base * SPREAD[s] for s in seeds})


@pytest.fixture(scope="module")
def suites(tmp_path_factory, monkeypatch_module):
    """Brax: all four tasks; Gymnasium: Hopper complete, Walker2d's SAC half way."""
    monkeypatch_module.setattr(stats, "REPS", 200)
    root = tmp_path_factory.mktemp("suites")
    brax, gym = str(root / "mujoco"), str(root / "gym")
    for env in mujoco_campaign.ENVS:
        _write_cell(brax, mujoco_campaign.table1_runs(env, "sac"), BASES[env])
        _write_cell(brax, mujoco_campaign.table1_runs(env, "catsac"), 1.2 * BASES[env])
    _write_cell(gym, gym_campaign.table1_runs("gym/Hopper-v5", "sac"), BASES["gym/Hopper-v5"])
    _write_cell(gym, gym_campaign.table1_runs("gym/Hopper-v5", "catsac"), 1.2 * BASES["gym/Hopper-v5"])
    _write(gym, gym_campaign.table1_runs("gym/Walker2d-v5", "sac")[0], {0: 100.0, 1: 100.0},
           [1000, 100_000])
    return brax, gym, root


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch


def test_gym_table1_has_the_papers_numbers_beside_ours(suites):
    _, gym, _ = suites
    assert gym_report.main(["--results", gym]) == 0
    text = open(os.path.join(gym, "table1.md")).read()
    assert text.startswith("# Table 1 on Gymnasium MuJoCo (v5): final evaluation return at 200K")
    row = next(line for line in text.splitlines() if line.startswith("| gym/Hopper-v5 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    sac = 3000.0 * SPREAD
    assert cells[1] == f"{sac.mean():.1f} ± {sac.std():.1f}" == "3000.0 ± 335.4"
    assert cells[2] == "3600.0 ± 402.5" and cells[3] == "+20%"
    assert cells[9:] == ["1341.2 ± 694.9", "3011.1 ± 274.1", "+125%"]  # the paper's hopper
    walker = next(line for line in text.splitlines() if line.startswith("| gym/Walker2d-v5 |"))
    assert "2 seeds, at 100K" in walker and "not run yet" in walker
    assert "| Hopper-v5-catsac-seeds2-3 | finished |" in text
    for name in ("fig1_learning_curves.png", "diagnostics.png"):
        assert open(os.path.join(gym, name), "rb").read(8) == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- the statistics

def test_probability_of_improvement_equals_rliables_with_ties():
    from rliable import metrics

    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 4, (5, 3)).astype(float), rng.integers(0, 4, (4, 3)).astype(float)
    y[:, 1] = x[:4, 1]  # ties across the algorithms
    assert stats.probability_of_improvement(x, y) == pytest.approx(
        metrics.probability_of_improvement(x, y), abs=1e-12)
    same = rng.normal(size=(4, 2))
    assert stats.probability_of_improvement(same, same) == 0.5


def test_interval_estimates_against_hand_computations():
    scores = np.array([[0.0], [1.0], [2.0], [3.0], [100.0], [4.0], [5.0], [6.0]])
    point, low, high = stats.interval(scores, stats.iqm, reps=300)
    assert point == 3.5  # the middle four of eight: 2, 3, 4, 5
    # a real interval (resamples with the outlier twice or more pull the IQM up): strictly
    # around the point, inside the data's range
    assert 0.0 < low < point < high < 100.0
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
    p, p_low, p_high = stats.improvement(x, y, reps=200)
    assert p == stats.probability_of_improvement(x, y) and 0.0 < p_low < p < p_high < 1.0
    assert stats.interval(np.full((4, 2), 1.5), stats.mean, reps=100) == (1.5, 1.5, 1.5)
    # every run of X above every run of Y: P = 1 in every resample
    assert stats.improvement(np.ones((4, 2)) + 1, np.ones((4, 2)), reps=100) == (1.0, 1.0, 1.0)
    # the same call twice: the same draws, and numpy's global generator left as it was
    state = np.random.get_state()[1].copy()  # noqa: NPY002 (the generator rliable draws from)
    assert stats.interval(scores, stats.iqm, reps=300) == (point, low, high)
    assert (np.random.get_state()[1] == state).all()  # noqa: NPY002


def test_seeds_needed_matches_the_textbook_two_sample_t_test():
    """Cohen's tables (two-sided, alpha 0.05, 80% power): d = 1 needs 17 a side, d = 0.5
    needs 64, d = 0.8 needs 26."""
    assert stats.seeds_needed(1.0, 1.0) == 17
    assert stats.seeds_needed(0.5, 1.0) == 64
    assert stats.seeds_needed(8.0, 10.0) == 26
    assert stats.power(17, 1.0, 1.0) >= 0.8 > stats.power(16, 1.0, 1.0)
    assert stats.seeds_needed(0.01, 1.0) is None  # beyond a thousand


def test_profile_and_iqm_curve_shapes_and_values():
    scores = np.array([[0.5, 1.5], [1.0, 2.0]])
    prof = stats.profile(scores, np.array([0.0, 0.75, 1.75, 3.0]), reps=100)
    assert prof.shape == (3, 4)
    np.testing.assert_allclose(prof[0], [1.0, 0.75, 0.25, 0.0])  # fraction of runs above tau
    # The bands by hand: each task's two runs are resampled (stratified); above 0.75, task 0
    # keeps 0, 1 or 2 of its runs (0.5, 1.0) and task 1 both: 2/4 to 4/4; above 1.75 task 0
    # none and task 1 0 to 2 of (1.5, 2.0): 0 to 2/4; every run is above 0 and none above 3.
    np.testing.assert_allclose(prof[1], [1.0, 0.5, 0.0, 0.0])
    np.testing.assert_allclose(prof[2], [1.0, 1.0, 0.5, 0.0])
    curve = stats.iqm_curve(np.stack([scores, 2 * scores], axis=2), reps=100)
    assert curve.shape == (3, 2)
    np.testing.assert_allclose(curve[0], [1.25, 2.5])  # middle two of 0.5, 1, 1.5, 2: 1.0, 1.5
    # a resample's middle two are task 0's larger run and task 1's smaller: (0.5 + 1.5) / 2
    # to (1.0 + 2.0) / 2, and twice that for the doubled scores
    np.testing.assert_allclose(curve[1], [1.0, 2.0])
    np.testing.assert_allclose(curve[2], [1.5, 3.0])


# ---------------------------------------------------------------- the report over both suites

def _table(text, heading):
    section = text.split(f"## {heading}")[1].split("\n## ")[0]
    return [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("| task") and
            not line.startswith("| tasks")]


@pytest.fixture(scope="module")
def pooled(suites):
    """The pooled report's directory over the two synthetic suites."""
    brax, gym, root = suites
    out = str(root / "pooled")
    assert pooled_report.main(["--brax-results", brax, "--gym-results", gym, "--out", out]) == 0
    return out


def stats_p(a, b):
    from scipy import stats as scipy_stats

    return scipy_stats.ttest_ind(a, b, equal_var=False).pvalue


def test_pooled_report_matches_a_hand_computation(pooled):
    out = pooled
    text = open(os.path.join(out, "report.md")).read()
    assert ("Complete: Brax halfcheetah, Brax walker2d, Brax hopper, Brax ant, Gymnasium "
            "Hopper-v5. Not complete yet: Gymnasium Walker2d-v5, Gymnasium HalfCheetah-v5, "
            "Gymnasium Ant-v5.") in text
    rows = {(r[0], r[1]): r[2:] for r in _table(text, "Aggregates")}
    assert set(rows) == {(g, m) for g in ("Brax (4 tasks)", "Gymnasium (1 task)", "pooled (5 tasks)")
                         for m in ("final", "last-10 mean")}
    # Normalised by SAC's mean, SAC's seeds score SPREAD on every task and CAT-SAC's 1.2 x
    # SPREAD: IQM (the middle half: 0.95 and 1.05) 1.0 and 1.2, means 1.0 and 1.2;
    # P(CAT-SAC > SAC) = 13 of the 16 pairs of a task.
    for key, (sac_iqm, cat_iqm, sac_mean, cat_mean, improvement) in rows.items():
        assert sac_iqm.startswith("1.00 [") and cat_iqm.startswith("1.20 ["), key
        assert sac_mean.startswith("1.00 [") and cat_mean.startswith("1.20 ["), key
        assert improvement.startswith(f"{13 / 16:.2f} ["), key
    task = {r[0]: r for r in _table(text, "Per task")}
    assert task["Gymnasium Hopper-v5"][1:4] == ["3000.0 ± 335.4", "3600.0 ± 402.5", "+20%"]
    robots = {r[0]: r[1:] for r in _table(text, "The two suites and the paper, robot by robot")
              if r[0] != "robot"}
    assert list(robots) == ["halfcheetah", "walker2d", "hopper", "ant"]
    p_brax = stats_p(2400.0 * SPREAD, 2000.0 * SPREAD)
    p_gym = stats_p(3600.0 * SPREAD, 3000.0 * SPREAD)
    assert robots["hopper"] == ["1341.2 ± 694.9", "2000.0 ± 223.6", "3000.0 ± 335.4", "+125%",
                                f"+20% ({p_brax:.3f})", f"+20% ({p_gym:.3f})"]
    assert robots["walker2d"][2] == robots["walker2d"][5] == "not complete"
    power = {r[0]: r for r in _table(text, "Seeds needed")}
    sac, cat = 2000.0 * SPREAD, 2400.0 * SPREAD
    sd = np.sqrt((sac.var(ddof=1) + cat.var(ddof=1)) / 2)
    paper_gain = 3011.1 / 1341.2 - 1
    assert power["Brax hopper"][3:] == [f"{paper_gain:+.0%}",
                                        str(stats.seeds_needed(paper_gain * 2000.0, sd)),
                                        str(stats.seeds_needed(200.0, sd))]
    for name in ("profiles.png", "aggregate_curves.png"):
        assert open(os.path.join(out, name), "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_pooled_report_is_the_same_bytes_on_a_second_run(suites, pooled, tmp_path):
    brax, gym, _ = suites
    first, second = pooled, str(tmp_path / "again")
    assert pooled_report.main(["--brax-results", brax, "--gym-results", gym, "--out", second]) == 0
    assert sorted(os.listdir(first)) == ["aggregate_curves.png", "profiles.png", "report.md"]
    for name in os.listdir(first):
        assert open(os.path.join(first, name), "rb").read() == open(os.path.join(second, name), "rb").read()


def test_pooled_report_with_no_complete_task_says_so(tmp_path):
    out = str(tmp_path / "pooled")
    assert pooled_report.main(["--brax-results", str(tmp_path / "none"), "--gym-results",
                               str(tmp_path / "none"), "--out", out]) == 0
    text = open(os.path.join(out, "report.md")).read()
    assert "Complete: none yet. Not complete yet: Brax halfcheetah," in text
    assert os.listdir(out) == ["report.md"]
