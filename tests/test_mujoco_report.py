"""The campaign's report (experiments/reports/mujoco_report.py) on synthetic results with known values:
Table 1's cells against hand computations, the baseline table, partial campaigns, figures."""

import os
import warnings

import numpy as np
import pytest
from scipy import stats

from experiments.campaigns import mujoco_campaign
from experiments.reports import mujoco_report as report
from experiments.reports import suite_report
from tests.helpers import campaign_value as _value
from tests.helpers import write_campaign_run as _write_run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

STEPS = [1000, 50_000] + list(range(91_000, 100_001, 1000)) + list(range(191_000, 200_001, 1000))
LAST_10_TO_100K = [1000] + list(range(91_000, 100_001, 1000))


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    results = str(tmp_path_factory.mktemp("results"))
    for env in mujoco_campaign.ENVS[:3]:  # ant left out: a campaign not yet complete
        # walker2d's SAC programs ran on one CPU kind only, its CAT-SAC programs on two
        sac_cpus = ("Xeon",) if env == "walker2d" else ("Xeon", "EPYC", "Xeon")
        for half, seeds in zip(mujoco_campaign.table1_runs(env, "sac"), (range(2), range(2, 4)), strict=True):
            _write_run(results, half, 0.0, seeds, STEPS, cpus=sac_cpus)
        for half, seeds in zip(mujoco_campaign.table1_runs(env, "catsac"), (range(2), range(2, 4)),
                               strict=True):
            _write_run(results, half, 100.0, seeds, STEPS, algo="catsac", wall_s=7200.0, sps=16.0,
                       cpus=("Xeon", "EPYC", "Xeon"))  # resumed on another machine and back
    # ant: only the first SAC program, half way
    _write_run(results, mujoco_campaign.table1_runs("ant", "sac")[0], 0.0, range(2), [1000, 50_000])
    _write_run(results, mujoco_campaign.BASELINE, 0.0, range(4),
               [1000, 50_000] + list(range(91_000, 100_001, 1000)))
    _write_run(results, mujoco_campaign.BASELINE_TE3, -3.0, range(4),
               [1000, 50_000] + list(range(91_000, 100_001, 1000)))
    _write_run(results, mujoco_campaign.BRAX, 5.0, range(3),
               [0, 6000, 50_000] + list(range(91_000, 100_001, 1000)))
    # bf16, seeds 0-3 to 100K: hopper 3 above the float32 CAT-SAC runs, halfcheetah 20 above
    for env, offset in (("hopper", 103.0), ("halfcheetah", 120.0)):
        _write_run(results, mujoco_campaign.bf16_run(env), offset, range(4),
                   [1000, 50_000] + list(range(91_000, 100_001, 1000)), algo="catsac")
    with warnings.catch_warnings():
        # CAT-SAC is SAC + 100 at every seed here, so the paired differences have no spread and
        # scipy warns of precision loss; no real pair of runs does that, and the paired section
        # has its own test on varied data.
        warnings.filterwarnings("ignore", "Precision loss", RuntimeWarning)
        written = report.report(results)
    return results, written


def test_table1_cells_match_a_hand_computation(results):
    path, _ = results
    text = open(os.path.join(path, "table1.md")).read()
    row = next(line for line in text.splitlines() if line.startswith("| hopper |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    sac_final = np.array([_value(0, s, 200_000) for s in range(4)])  # 200, 210, 220, 230
    cat_final = sac_final + 100
    assert cells[1] == f"{sac_final.mean():.1f} ± {sac_final.std():.1f}" == "215.0 ± 11.2"
    assert cells[2] == "315.0 ± 11.2"
    assert cells[3] == f"{(315 - 215) / 215:+.0%}" == "+47%"
    assert cells[4] == f"{stats.ttest_ind(cat_final, sac_final, equal_var=False).pvalue:.3f}"
    sac_last = np.array([np.mean([_value(0, s, t) for t in range(191_000, 200_001, 1000)])
                         for s in range(4)])
    assert cells[5] == f"{sac_last.mean():.1f} ± {sac_last.std():.1f}" == "210.5 ± 11.2"
    assert cells[9:] == ["1341.2 ± 694.9", "3011.1 ± 274.1", "+125%"]
    ant = next(line for line in text.splitlines() if line.startswith("| ant |"))
    assert ant.count("2 seeds, at 50K") == 2 and ant.count("not run yet") == 2


def test_cost_table_has_wall_time_and_program_rate(results):
    text = open(os.path.join(results[0], "table1.md")).read()
    row = next(line for line in text.splitlines() if line.startswith("| hopper-catsac-seeds2-3 |"))
    # 2 h; 16 env-steps/s per seed in the learning chunks (the random phase left out) x 2 seeds
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "hopper-catsac-seeds2-3", "finished", "2.00", "32.0", "16.0", "Xeon, EPYC", "abcdef0"]
    assert "| ant-sac-seeds0-1 | at step 50000 |" in text
    assert "| ant-sac-seeds2-3 | not run yet |" in text


def test_program_rate_is_steps_over_time_when_chunks_differ():
    """A chunk at 10 env-steps/s and one at 30 take 100 s and 33.3 s for 2000 steps: 15
    env-steps/s per seed, not the 20 of averaging the speeds; the random phase is left out."""
    rows = [{"step": step, "seed": seed, "env_steps_per_s": sps}
            for step, sps in ((5000, 500.0), (6000, 10.0), (7000, 30.0)) for seed in (0, 1)]
    hours, rate = suite_report.run_cost(rows, {"wall_s": 1800.0}, 2)
    assert hours == 0.5 and rate == pytest.approx(2 * 2000 / (100 + 1000 / 30)) == 30.0
    assert suite_report.training_seconds(rows) == pytest.approx(10 + 100 + 1000 / 30)


def test_a_missing_evaluation_in_the_last_10_is_refused_and_writes_nothing(tmp_path, capsys):
    """The tables say the last 10 evaluations are 191K..200K: a gap is an error, not a
    quietly wider window, and the report already there is kept whole."""
    run = mujoco_campaign.table1_runs("walker2d", "sac")[0]
    _write_run(str(tmp_path), run, 0.0, range(2), [s for s in STEPS if s != 195_000])
    (tmp_path / "table1.md").write_text("the last report")
    assert report.main(["--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: walker2d sac: the last 10 evaluations up to step 200000") and \
        err.count("\n") == 1
    assert (tmp_path / "table1.md").read_text() == "the last report"
    assert sorted(os.listdir(tmp_path)) == ["runs", "table1.md"]


def test_overhead_of_finished_envs_matches_a_hand_computation(results):
    text = open(os.path.join(results[0], "table1.md")).read()
    row = next(line for line in text.splitlines()
               if line.startswith("| hopper |") and line.count("|") == 8)
    # chunks of one seed: 1000 steps at 5 env-steps/s, then 199K at 20 (SAC) or 16 (CAT-SAC)
    sac, cat = 2 * (200 + 199_000 / 20) / 3600, 2 * (200 + 199_000 / 16) / 3600
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "hopper", "2.00", "4.00", "+100.0%", f"{sac:.2f}", f"{cat:.2f}", f"{cat / sac - 1:+.1%}"]
    assert f"{cat / sac - 1:+.1%}" == "+24.5%"
    walker = next(line for line in text.splitlines()
                  if line.startswith("| walker2d |") and line.count("|") == 8)
    assert [c.strip() for c in walker.strip("|").split("|")] == [
        "walker2d", "2.00", "4.00", "CPU kinds differ", f"{sac:.2f}", f"{cat:.2f}", "CPU kinds differ"]
    assert not any(line.startswith("| ant |") and line.count("|") == 8 for line in text.splitlines())


def test_diagnostics_of_complete_envs_match_a_hand_computation(results):
    text = open(os.path.join(results[0], "table1.md")).read()
    rows = [line for line in text.splitlines() if line.count("|") == 11 and "%" in line]
    # ant (only half of one cell) is left out; the second half's chunks alone count: 10 of
    # 1000 steps each, 100K env steps over 40 (CAT-SAC) or 20 (SAC) ended episodes
    assert [r.split("|")[1].strip() for r in rows] == ["halfcheetah", "walker2d", "hopper"]
    assert [c.strip() for c in rows[2].strip("|").split("|")] == [
        "hopper", "10.0%", "20.0%", "40.0%", "20.0%", "10.0%", "-5.80 / -6.00", "-3.00 / -3.00",
        "0.200 / 0.100", "2500 (2500-2500) / 5000 (5000-5000)"]


def test_baseline_compares_seeds_0_to_2_at_100k(results):
    text = open(os.path.join(results[0], "baseline.md")).read()
    ours = next(line for line in text.splitlines() if line.startswith("| catsac_jax SAC"))
    # ours: seeds 0-2 of the halfcheetah run (seed 3 left out), cut at 100K
    assert "| 3 | 60.0 ± 8.2 | 110.0 ± 8.2 | 105.5 ± 8.2 | 100, 110, 120 |" in ours
    te3 = next(line for line in text.splitlines() if line.startswith("| catsac_jax SAC (target entropy -3"))
    assert "| 3 | 57.0 ± 8.2 | 107.0 ± 8.2 | 102.5 ± 8.2 | 97, 107, 117 |" in te3
    brax = next(line for line in text.splitlines() if line.startswith("| Brax SAC"))
    assert "| 3 | 65.0 ± 8.2 | 115.0 ± 8.2 | 110.5 ± 8.2 | 105, 115, 125 |" in brax
    # each of ours against Brax: 5.0 within a seed std of 8.2, 8.0 too
    assert "= -6) vs Brax: difference of the last-10 means: 5.0; the larger seed std: 8.2" in text
    assert "as Brax) vs Brax: difference of the last-10 means: 8.0; the larger seed std: 8.2" in text
    assert text.count("agree within the seed spread") == 2


def test_precision_check_compares_the_same_seeds_at_100k(results):
    text = open(os.path.join(results[0], "precision.md")).read()
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in text.splitlines() if line.startswith("| h")}
    # float32: seeds 0-3 of the CAT-SAC cell at 100K: 200, 210, 220, 230; bf16 3 above each
    f32, bf16 = np.array([200.0, 210, 220, 230]), np.array([203.0, 213, 223, 233])
    f32_last = np.array([np.mean([_value(100, s, t) for t in range(91_000, 100_001, 1000)])
                         for s in range(4)])
    assert rows["hopper"][1:7] == ["215.0 ± 11.2", "218.0 ± 11.2", "+1%", "yes",
                                   f"{f32_last.mean():.1f} ± {f32_last.std():.1f}",
                                   f"{f32_last.mean() + 3:.1f} ± {f32_last.std():.1f}"]
    assert rows["hopper"][7] == f"{stats.ttest_ind(f32_last + 3, f32_last, equal_var=False).pvalue:.3f}"
    assert abs(bf16.mean() - f32.mean()) <= f32.std()  # the hand check behind "yes"
    # 20 above: outside the float32 spread (std 11.2), though the ratio is small
    assert rows["halfcheetah"][1:5] == ["215.0 ± 11.2", "235.0 ± 11.2", "+9%", "no"]


def test_precision_check_leaves_out_the_float32_seeds_bf16_did_not_run(tmp_path, monkeypatch):
    """With fewer bf16 seeds than the cell has, only the same seeds are compared."""
    monkeypatch.setattr(mujoco_campaign, "BF16_SEEDS", (0, 1, 2))
    results = str(tmp_path)
    for half, seeds in zip(mujoco_campaign.table1_runs("hopper", "catsac"), (range(2), range(2, 4)),
                           strict=True):
        _write_run(results, half, 100.0, seeds, LAST_10_TO_100K, algo="catsac")
    _write_run(results, mujoco_campaign.bf16_run("hopper"), 103.0, range(3), LAST_10_TO_100K,
               algo="catsac")
    text, _ = report.precision_check(results)
    row = next(line for line in text.splitlines() if line.startswith("| hopper |"))
    # seeds 0-2 at 100K: 200, 210, 220 (seed 3's 230 left out), bf16 3 above each
    assert [c.strip() for c in row.strip("|").split("|")][1:5] == [
        "210.0 ± 8.2", "213.0 ± 8.2", "+1%", "yes"]


def test_precision_check_of_runs_not_finished(tmp_path):
    results = str(tmp_path)
    text, _ = report.precision_check(results)
    assert text.count("| not run yet | not run yet |") == 2
    # float32: only the program of seeds 0-1 at 50K; bf16 seeds 0-3 at 50K
    _write_run(results, mujoco_campaign.table1_runs("hopper", "catsac")[0], 100.0, range(2),
               [1000, 50_000], algo="catsac")
    _write_run(results, mujoco_campaign.bf16_run("hopper"), 100.0, range(4), [1000, 50_000], algo="catsac")
    text, _ = report.precision_check(results)
    assert "| hopper | at 50K (2 of 4 seeds run) | at 50K |" in text


def test_figures_are_pngs(results):
    _, written = results
    names = sorted(os.path.basename(p) for p in written if p.endswith(".png"))
    assert names == ["baseline.png", "diagnostics.png", "fig1_learning_curves.png", "precision.png"]
    for path in written:
        if path.endswith(".png"):
            assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
            assert os.path.getsize(path) > 10_000


def test_an_empty_campaign_reports_nothing_run(tmp_path):
    written = report.report(str(tmp_path))
    assert {os.path.basename(p) for p in written} == {"table1.md", "baseline.md", "precision.md",
                                                      "fig1_learning_curves.png"}
    assert open(tmp_path / "table1.md").read().count("not run yet") == 4 * 4 + 16


def test_seed_by_seed_differences_match_a_hand_computation():
    """Differences in seed order, the paired p from the differences alone, and the Welch
    interval against scipy's own; an env with a cell not complete is left out."""
    sac = (np.array([100.0, 200.0, 300.0, 400.0]), np.array([110.0, 190.0, 310.0, 390.0]))
    cat = (sac[0] + [50.0, -20.0, 10.0, 40.0], sac[1] + [30.0, 60.0, -10.0, 20.0])
    lines = suite_report.paired_section({"hopper": {"sac": sac, "catsac": cat},
                                   "ant": {"sac": "not run yet", "catsac": "2 seeds, at 50K"}})
    rows = [line for line in lines if line.startswith("| hopper |") or line.startswith("| ant |")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    d = np.array([30.0, 60.0, -10.0, 20.0])  # the last-10 differences
    t = d.mean() / (d.std(ddof=1) / 2)
    assert cells[1:4] == ["+50, -20, +10, +40", f"{stats.ttest_1samp([50, -20, 10, 40], 0).pvalue:.3f}",
                          "+30, +60, -10, +20"]
    assert cells[4] == f"{2 * stats.t.sf(abs(t), 3):.3f}"
    ci = stats.ttest_ind(cat[1], sac[1], equal_var=False).confidence_interval(0.95)
    assert cells[5] == f"{ci.low:+.0f} to {ci.high:+.0f}"
    assert suite_report.welch_interval(cat[1], sac[1]) == pytest.approx((ci.low, ci.high))


def test_seed_by_seed_section_says_when_no_env_is_complete(tmp_path):
    report.report(str(tmp_path))
    text = (tmp_path / "table1.md").read_text()
    assert "| (no env has both cells complete yet) |" in text
