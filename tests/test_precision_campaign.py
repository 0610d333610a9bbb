"""The bfloat16 learning check: its programs are Table 1's plus one key, and its report's verdict
(what `precision=auto` may pick) follows the results, on synthetic results with known values
and on the committed ones."""

import os

import numpy as np
from scipy import stats

from catsac_jax.host import precision_probe
from experiments.campaigns import mujoco_campaign, precision_campaign
from experiments.reports import precision_report
from tests.helpers import write_campaign_run

STEPS = [1000, 50_000] + list(range(91_000, 100_001, 1000)) + list(range(191_000, 200_001, 1000))


def test_each_bf16_program_is_its_table1_program_plus_the_precision():
    """Same keys, seeds and pinned code as the float32 program it is compared with, so seed s
    of both starts from the same networks and random-phase data."""
    names = [t.run.name for t in precision_campaign.TASKS]
    assert len(precision_campaign.TASKS) == 2 * 2 * 2 * len(precision_campaign.STAGES)
    assert [t.until for t in precision_campaign.TASKS[:2]] == [100_000, 200_000]
    assert len(set(names)) == len(names) // len(precision_campaign.STAGES)
    for env in precision_campaign.ENVS:
        for algo in precision_campaign.ALGOS:
            ours, theirs = precision_campaign.bf16_runs(env, algo), mujoco_campaign.table1_runs(env, algo)
            for bf16, f32 in zip(ours, theirs, strict=True):
                assert bf16.keys == f32.keys + ("precision=bfloat16",)
                assert bf16.code == mujoco_campaign.PINNED_CODE[env] and bf16.total_steps == f32.total_steps
                assert bf16.name == f32.name.replace(f"-{algo}-", f"-{algo}-bf16-")
    # every cell's seeds 0-1 come before any seeds 2-3
    halves = [t.run.name.endswith("seeds0-1") for t in precision_campaign.TASKS]
    assert halves == sorted(halves, reverse=True)


def _results(tmp_path, bf16_offset, cells=None, bf16_steps=STEPS):
    """float32 Table 1 cells (return = 10 seed + step / 1000 + algo offset) and bf16 cells
    `bf16_offset` above their float32 cell, seeds 2-3 2 less (`cells`: which bf16 cells exist)."""
    table1, results = str(tmp_path / "mujoco"), str(tmp_path / "precision")
    os.makedirs(results)
    for env in precision_campaign.ENVS:
        for algo, offset in (("sac", 0.0), ("catsac", 100.0)):
            for run, seeds in zip(mujoco_campaign.table1_runs(env, algo), (range(2), range(2, 4)),
                                  strict=True):
                write_campaign_run(table1, run, offset, seeds, STEPS, algo=algo, sps=20.0,
                           cpus=("EPYC",))
            if cells is None or (env, algo) in cells:
                # seeds 2-3 a further 2 below: the seed-by-seed differences have some spread
                for half, run in enumerate(precision_campaign.bf16_runs(env, algo)):
                    write_campaign_run(results, run, offset + bf16_offset(env, algo) - 2.0 * half,
                               range(2 * half, 2 * half + 2), bf16_steps, algo=algo, sps=12.5,
                               cpus=("EPYC",))
    return results, table1


def _row(text, env, algo, section=0):
    """The cells of the env's and algorithm's row in the `section`-th table."""
    table = text.split("\n## ")[section]
    row = next(ln for ln in table.splitlines() if ln.startswith(f"| {env} | {algo} |"))
    return [c.strip() for c in row.strip("|").split("|")]


def test_a_bf16_cell_far_below_float32_loses_and_auto_keeps_float32(tmp_path):
    """hopper CAT-SAC 50 below its float32 seeds (spread 11.2): Welch p by hand, 'yes', and
    the verdict False; the cells only 1 below do not lose."""
    results, table1 = _results(tmp_path, lambda env, algo: -50.0 if (env, algo) == ("hopper", "catsac")
                               else -1.0)
    precision_report.report(results, table1)
    text = open(os.path.join(results, "precision.md")).read()
    f32_last = np.array([100 + 10 * s + np.mean(np.arange(191, 201)) for s in range(4)])
    b16_last = f32_last - 50 - np.array([0, 0, 2, 2])
    p = stats.ttest_ind(b16_last, f32_last, equal_var=False).pvalue
    cells = _row(text, "hopper", "CAT-SAC")
    assert cells[5] == f"{f32_last.mean():.1f} ± {f32_last.std():.1f}"
    assert cells[6] == f"{b16_last.mean():.1f} ± {b16_last.std():.1f}"
    assert cells[8] == f"{p:.3f}" and p < 0.05 and cells[10] == "yes"
    assert _row(text, "hopper", "SAC")[10] == "no"
    assert "loses beyond noise on hopper CAT-SAC. BF16_LEARNS_AS_WELL = False" in text
    assert precision_report.verdict(precision_report.cells(results, table1)) is False
    # the cost table: 20 vs 12.5 env-steps/s is 50 vs 80 s per 1K steps
    assert _row(text, "hopper", "SAC", section=1)[2:7] == ["50.0", "80.0", "1.60x", "EPYC", "EPYC"]
    assert os.path.exists(os.path.join(results, "precision.png"))


def test_bf16_as_good_or_better_everywhere_settles_true(tmp_path):
    results, table1 = _results(tmp_path, lambda env, algo: 5.0)  # seeds 2-3: 3 above
    assert precision_report.verdict(precision_report.cells(results, table1)) is True
    precision_report.report(results, table1)
    assert "loses beyond noise in no cell. BF16_LEARNS_AS_WELL = True" in open(
        os.path.join(results, "precision.md")).read()


def test_an_incomplete_campaign_settles_nothing(tmp_path):
    """One cell not run, another half way: None, whatever the finished cells say."""
    results, table1 = _results(tmp_path, lambda env, algo: -50.0,
                               cells={("hopper", "sac"), ("hopper", "catsac")})
    found = precision_report.cells(results, table1)
    assert precision_report.verdict(found) is None
    precision_report.report(results, table1)
    text = open(os.path.join(results, "precision.md")).read()
    assert _row(text, "halfcheetah", "SAC")[2:4] == ["215.0 ± 11.2", "not run yet"]
    assert "Not settled: 2 of 4 cells incomplete" in text
    half_way, _ = _results(tmp_path / "half", lambda env, algo: 0.0, bf16_steps=STEPS[:12])
    assert precision_report.verdict(precision_report.cells(half_way, table1)) is None
    assert _row(precision_report.text(precision_report.cells(half_way, table1)),
                "hopper", "SAC")[3] == "at 100K"


def test_the_shipped_auto_rule_is_what_the_committed_results_support():
    """BF16_LEARNS_AS_WELL (what precision=auto reads) must be the committed campaign's
    verdict: None while it is incomplete, then its outcome."""
    found = precision_report.cells(precision_campaign.RESULTS, mujoco_campaign.RESULTS)
    assert precision_probe.BF16_LEARNS_AS_WELL is precision_report.verdict(found)



def test_the_report_command_writes_or_says_why_not_in_one_line(tmp_path, capsys):
    """Every report script's main() (suite_report.report_command): the written paths on
    stdout, exit 0; results that cannot be reported: one line on stderr, exit 2, nothing
    written."""
    results, table1 = _results(tmp_path, lambda env, algo: 0.0)
    assert precision_report.main(["--results", results, "--table1", table1]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"wrote {os.path.join(results, name)}" for name in ("precision.md", "precision.png")]
    broken = tmp_path / "broken"
    broken.mkdir()
    with open(os.path.join(table1, "runs", "hopper-sac-seeds0-1", "metrics.csv")) as fh:
        rows = fh.read().splitlines()
    # the evaluation at 195K gone: the last 10 are not every 1000 steps
    with open(os.path.join(table1, "runs", "hopper-sac-seeds0-1", "metrics.csv"), "w") as fh:
        fh.write("\n".join(r for r in rows if not r.startswith("195000,")) + "\n")
    assert precision_report.main(["--results", str(broken), "--table1", table1]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: hopper sac float32: the last 10 evaluations") and err.count("\n") == 1
    assert os.listdir(broken) == []
