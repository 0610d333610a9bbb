"""The mechanism study: the danger table (hand computations, and from a real checkpoint), the
campaign's arms and stages, the engine's per-stage analyses, and the report."""

import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from catsac_jax.host import cli
from experiments.campaigns import campaign, gym_campaign
from experiments.campaigns import mechanism_campaign as mechanism
from experiments.reports import mechanism_report
from experiments.studies import mechanism_danger as danger
from tests.helpers import REPO, TINY_ARGS, write_campaign_run

INF = math.inf


def test_steps_to_termination_by_hand():
    # two episodes: steps 0-3 terminate at 3; steps 4-6 are truncated at 6; 7-8 never end
    terminated = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0], bool)
    truncated = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0], bool)
    np.testing.assert_array_equal(danger.steps_to_termination(terminated, truncated),
                                  [4, 3, 2, 1, INF, INF, INF, INF, INF])
    # a step both flags mark counts as a termination
    both = np.array([0, 1], bool)
    np.testing.assert_array_equal(danger.steps_to_termination(both, both), [2, 1])


def test_level_rows_by_hand_on_a_tiny_rollout():
    """Six states of a rollout: their levels, the steps left before a fall, the sampled
    entropy and the temperature."""
    levels = np.array([-1, 0, 0, 2, 2, 3])
    left = np.array([INF, 30, 5, 60, 2, 1])
    entropy = np.array([1.0, 2.0, 4.0, 0.5, 1.5, 3.0])
    alpha = np.array([0.1, 0.2, 0.2, 0.4, 0.4, 0.8])
    rows = {r["level"]: r for r in danger.level_rows(levels, left, entropy, alpha, num_levels=3)}
    assert list(rows) == [-1, 0, 2, 3, "all"]  # levels without states are left out
    want = {-1: (1, 1 / 6, 0.0, 0.0, 1.0, 0.1), 0: (2, 2 / 6, 0.5, 1.0, 3.0, 0.2),
            2: (2, 2 / 6, 0.5, 0.5, 1.0, 0.4), 3: (1, 1 / 6, 1.0, 1.0, 3.0, 0.8),
            "all": (6, 1.0, 3 / 6, 4 / 6, 2.0, 2.1 / 6)}
    for level, (states, share, w10, w50, ent, alp) in want.items():
        r = rows[level]
        assert r["states"] == states
        assert r["share"] == pytest.approx(share)
        assert (r["within_10"], r["within_50"]) == (pytest.approx(w10), pytest.approx(w50))
        assert (r["entropy"], r["alpha"]) == (pytest.approx(ent), pytest.approx(alp))


def test_buffer_streams_follow_each_envs_order_through_a_wrap():
    """Two envs, a full buffer of 8 slots written from ptr 4: the oldest slot is 4, and env j
    holds every other slot of that order."""
    order = [4, 5, 6, 7, 0, 1, 2, 3]  # time order of the slots
    term, trunc = np.zeros((1, 8), bool), np.zeros((1, 8), bool)
    term[0, 0] = True  # env 0's third transition (order position 4) terminates
    trunc[0, 3] = True  # env 1's fourth (position 7) is truncated
    obs = np.zeros((1, 8, 1), np.float32)
    obs[0, :, 0] = np.arange(8)
    buffer = {"size": np.array([8]), "ptr": np.array([4]), "data.obs": obs,
              "data.terminated": term, "data.truncated": trunc}
    stream_obs, left, counts = danger.buffer_streams(buffer, num_envs=2)
    np.testing.assert_array_equal(stream_obs[0, :, 0], order)
    # env 0 (positions 0, 2, 4, 6): terminates at its third step; env 1: truncated
    np.testing.assert_array_equal(left[0], [3, INF, 2, INF, 1, INF, INF, INF])
    assert counts == [(2, 1)]



def test_buffer_streams_of_the_real_buffer_where_the_envs_do_not_divide_its_capacity():
    """Three envs writing 4 loop steps into 5 slots of `algo.buffer` (it wraps mid-step):
    each env's stored transitions, in time order, give the steps left before its own fall."""
    from catsac_jax.algo import buffer as replay
    from catsac_jax.algo.transition import Transition, example_transition

    num_envs, steps, capacity = 3, 4, 5
    falls = {(0, 3), (2, 2)}  # (env, loop step) transitions that terminate
    buf = replay.init(example_transition(1, 1), capacity)
    zeros = np.zeros(num_envs, np.float32)
    for t in range(steps):
        obs = np.array([[10.0 * t + e] for e in range(num_envs)], np.float32)
        buf = replay.add(buf, Transition(
            obs=obs, action=zeros[:, None], reward=zeros, next_obs=obs,
            terminated=np.array([(e, t) in falls for e in range(num_envs)]),
            truncated=np.zeros(num_envs, bool)))
    leaves = {"size": np.asarray(buf.size)[None], "ptr": np.asarray(buf.ptr)[None],
              **{f"data.{f}": np.asarray(getattr(buf.data, f))[None]
                 for f in ("obs", "terminated", "truncated")}}
    stream_obs, left, counts = danger.buffer_streams(leaves, num_envs)
    # the 5 newest of the 12 writes: step 2's envs 1, 2 and step 3's envs 0, 1, 2
    assert stream_obs[0, :, 0].tolist() == [21.0, 22.0, 30.0, 31.0, 32.0]
    # env 1 never falls; env 2 falls at step 2 (its step-3 transition does not end);
    # env 0 falls at step 3
    np.testing.assert_array_equal(left[0], [INF, 1, 1, INF, INF])
    assert counts == [(2, 2)]

def test_the_arms_are_gym_table1_programs_with_one_change_each():
    names = [t.run.name for t in mechanism.TASKS]
    programs = {t.run.name: t.run for t in mechanism.TASKS}
    arms = sum(len(a) for a in mechanism.ENV_ARMS.values())
    assert (arms, len(programs), len(mechanism.TASKS)) == (13, 26, 78)
    for name in programs:  # three stages each, in order
        assert [t.until for t in mechanism.TASKS if t.run.name == name] == list(mechanism.STAGES)
    # every arm's seeds 0-1 before any seeds 2-3
    assert max(i for i, n in enumerate(names) if "seeds0-1" in n) < min(
        i for i, n in enumerate(names) if "seeds2-3" in n)
    for env, env_arms in mechanism.ENV_ARMS.items():
        for arm in env_arms:
            for run, ref in zip(mechanism.arm_runs(env, arm), gym_campaign.table1_runs(env, "catsac"),
                                strict=True):
                assert set(run.keys) - set(ref.keys) == set(mechanism.ARMS[arm]) - {"algo=catsac"}
                assert set(ref.keys) - set(run.keys) == ({"algo=catsac"} if arm == "sacdiag" else set())
                code = mechanism.CAPPED_CODE if arm.startswith("lambda") else mechanism.CODE
                assert (run.total_steps, run.code) == (200_000, code)
                cfg, _ = cli.parse_args(list(run.keys))
                assert (cfg.seeds, cfg.buffer_size, cfg.env) == (2, 200_000, env)
    cfg, _ = cli.parse_args(list(mechanism.arm_runs("gym/Walker2d-v5", "lambda4")[0].keys))
    assert (cfg.algo, cfg.level_scale) == ("catsac", 4.0)
    cfg, _ = cli.parse_args(list(mechanism.arm_runs("gym/Walker2d-v5", "sacdiag")[1].keys))
    assert (cfg.algo, cfg.curiosity, cfg.seed) == ("sac", "xrnd", 2)
    # a diagnostic SAC costs what CAT-SAC does in the estimates (it trains the model)
    assert campaign._cost_kind(mechanism.arm_runs("gym/Walker2d-v5", "sacdiag")[0]) == "catsac"


def test_the_pinned_commit_has_the_arms_keys():
    config = subprocess.run(["git", "show", f"{mechanism.CODE}:catsac_jax/config.py"], cwd=REPO,
                            capture_output=True, text=True, check=True).stdout
    assert "level_scale: float" in config and "curiosity_obs_norm: bool" in config
    # level_scale's arms train with the commit that caps their targets; the others without
    def source(commit, path):
        return subprocess.run(["git", "show", f"{commit}:{path}"], cwd=REPO, capture_output=True,
                              text=True, check=True).stdout

    cap = "base + num_levels_k)"  # the cap in temperature.target_entropy
    assert cap in source(mechanism.CAPPED_CODE, "catsac_jax/algo/temperature.py")
    assert cap not in source(mechanism.CODE, "catsac_jax/algo/temperature.py")


# ---------------------------------------------------------------- from real checkpoints

FALLING = ("env=tests.user_envs:make_falling_point", "episode_length=100")


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    """A tiny two-stage campaign of SAC with a diagnostic model on an env whose episodes
    terminate, with the danger table after each stage (the real script, 3 episodes)."""
    base = tmp_path_factory.mktemp("mechanism")
    results, runs = str(base / "results"), str(base / "runs")
    keys = tuple(a for a in TINY_ARGS if not a.startswith(("env=", "episode_length=")))
    run = campaign.Run("falling-sacdiag", keys + FALLING + ("algo=sac", "curiosity=xrnd", "seeds=2"), 400)
    tasks = [campaign.Task(run, 200), campaign.Task(run, 400)]
    command = [sys.executable, mechanism.DANGER, "--episodes", "3"]
    calls = base / "report_calls.txt"  # a report that records what it found at each call
    (base / "report.py").write_text(
        "import os, sys\n"
        f"found = sorted(n for n in os.listdir({str(base / 'results' / 'runs' / run.name)!r}) "
        "if n.startswith('danger-'))\n"
        f"open({str(calls)!r}, 'a').write(' '.join(found) + '\\n')\n")
    report = ([sys.executable, str(base / "report.py")], "make report")
    first = campaign.Campaign(tasks, results, runs, analyses=[(command, "danger")],
                              reports=[report]).run()
    report_calls = calls.read_text().splitlines()
    out = campaign.results_dir(results, run)
    mtimes = {n: os.stat(os.path.join(out, n)).st_mtime_ns for n in os.listdir(out)}
    again = campaign.Campaign(tasks, results, runs, analyses=[(command, "danger")]).run()
    return dict(run=run, results=results, runs=runs, out=out, codes=(first, again), mtimes=mtimes,
                report_calls=report_calls)


@pytest.mark.slow
def test_each_stage_publishes_its_danger_table(analysed):
    assert analysed["codes"] == (0, 0)
    out = analysed["out"]
    assert {"danger-200.csv", "danger-400.csv", "seed0.policy"} <= set(os.listdir(out))
    assert {n: os.stat(os.path.join(out, n)).st_mtime_ns for n in os.listdir(out)} == analysed["mtimes"]
    for step in (200, 400):
        rows = danger.read_rows(os.path.join(out, f"danger-{step}.csv"))
        assert list(rows[0]) == list(danger.COLUMNS)
        assert {(r["seed"], r["source"]) for r in rows} == {
            (s, src) for s in ("0", "1") for src in danger.SOURCES}
        for seed in ("0", "1"):
            for source in danger.SOURCES:
                mine = [r for r in rows if (r["seed"], r["source"]) == (seed, source)]
                levels, total = mine[:-1], mine[-1]
                assert total["level"] == "all"
                assert all(-1 <= int(r["level"]) <= 1 for r in levels)  # K = |A| = 1
                assert sum(int(r["states"]) for r in levels) == int(total["states"])
                assert sum(float(r["share"]) for r in levels) == pytest.approx(1.0, abs=1e-5)
                assert all(float(r["within_10"]) <= float(r["within_50"]) for r in mine)
                if source == "buffer":  # every transition stored so far, every episode it saw
                    assert int(total["states"]) == step
                    assert int(total["terminations"]) > 0  # the point falls
                else:
                    assert int(total["episodes"]) == 3
                    assert int(total["states"]) <= 3 * 100


@pytest.mark.slow
def test_the_report_follows_every_stage_so_it_is_never_behind_its_tables(analysed):
    assert analysed["report_calls"] == ["danger-200.csv", "danger-200.csv danger-400.csv"]


@pytest.mark.slow
def test_the_buffers_danger_rows_match_its_episodes(analysed):
    """The buffer's episodes as the published metrics count them: each chunk's `episodes`
    (ended in it) summed over the chunks up to the stage."""
    rows = danger.read_rows(os.path.join(analysed["out"], "danger-400.csv"))
    with open(os.path.join(analysed["out"], "metrics.csv"), newline="") as fh:
        metrics = list(csv.DictReader(fh))
    for seed in ("0", "1"):
        ended = sum(float(r["episodes"]) for r in metrics if r["seed"] == seed)
        total = next(r for r in rows if (r["seed"], r["source"], r["level"]) == (seed, "buffer", "all"))
        assert int(total["episodes"]) == int(ended)


@pytest.mark.slow
def test_a_stopped_or_failed_analysis_publishes_nothing(analysed, tmp_path):
    run_dir = os.path.join(analysed["runs"], analysed["run"].name)
    failing = tmp_path / "fail.py"
    failing.write_text("import sys\nsys.exit(3)\n")
    runner = campaign.Campaign([], str(tmp_path / "r"), str(tmp_path / "d"),
                               analyses=[([sys.executable, str(failing)], "other")])
    assert runner._analyse(analysed["run"], run_dir, 400) == 3
    assert not os.path.exists(os.path.join(run_dir, campaign.ANALYSES_DIR, "other-400.csv"))
    runner.stop_signal = 2  # asked to stop: not run, and not published without it
    assert runner._analyse(analysed["run"], run_dir, 400) == 130


@pytest.mark.slow
def test_a_sac_run_without_a_model_is_refused_in_one_line(tmp_path):
    from catsac_jax import train

    keys = [a for a in TINY_ARGS if not a.startswith(("env=", "episode_length="))]
    cfg, _ = cli.parse_args(keys + list(FALLING) + ["algo=sac", "total_steps=200",
                                                     f"run_dir={tmp_path / 'sac'}"])
    train.run(cfg, progress=False)
    proc = subprocess.run([sys.executable, mechanism.DANGER, str(tmp_path / "sac")], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and "algo=sac curiosity=xrnd" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------- the report

def _danger_file(path, rows):
    danger.write_rows(path, [dict(zip(danger.COLUMNS, r, strict=True)) for r in rows])


def _fake_results(tmp_path, second_states=1, second_low=0.0):
    """Walker2d-v5 CAT-SAC's two programs with a danger table at 50K each: per seed 30 states
    at level -1 (within 10 steps of a fall: 0, or `second_low` in the second program) and 10
    at +2 (half of them within 10 in the first program, a quarter in the second), the second
    program's state counts times `second_states`."""
    results = tmp_path / "results"
    first, second = mechanism.arm_runs("gym/Walker2d-v5", "catsac")
    # step, seed, source, level, states, share, within_10, within_50, entropy, alpha, episodes, terms
    for run, seeds, w, m, low in ((first, (0, 1), 0.5, 1, 0.0),
                                  (second, (2, 3), 0.25, second_states, second_low)):
        out = results / "runs" / run.name
        out.mkdir(parents=True)
        rows = []
        for seed in seeds:
            for source in danger.SOURCES:
                rows += [(50000, seed, source, -1, 30 * m, 0.75, low, 0.1, 2.0, 0.5, 10, 5),
                         (50000, seed, source, 2, 10 * m, 0.25, w, 1.0, 1.0, 0.25, 10, 5),
                         (50000, seed, source, "all", 40 * m, 1.0, (30 * low + 10 * w) / 40,
                          0.325, 1.75, 0.4375, 10, 5)]
        _danger_file(str(out / "danger-50000.csv"), rows)
    return str(results)


def test_the_report_pools_the_seeds_by_their_states(tmp_path):
    results = _fake_results(tmp_path)
    tables = mechanism_report.arm_tables(results, "gym/Walker2d-v5", "catsac")
    assert list(tables) == [50000] and len(tables[50000]) == 4 * 3 * 3
    pool = mechanism_report.pooled(tables[50000])
    high = pool[("sampling", "2")]
    assert (high["states"], high["seeds"]) == (40, 4)
    assert high["share"] == pytest.approx(0.25)
    assert high["within_10"] == pytest.approx((2 * 10 * 0.5 + 2 * 10 * 0.25) / 40)
    band = mechanism_report.band_of(pool, "deterministic", lambda k: k >= 2)
    assert band["within_10"] == pytest.approx(0.375)
    summary = "\n".join(mechanism_report.summary_lines(results))
    # k <= 0, k >= +2, all states (base rate), their ratio per seed (4.0 each), share at +2
    assert ("| Walker2d-v5 | CAT-SAC (re-run) | 50K | 4 | det. | 0.0% | 37.5% | 9.4% | "
            "4.0x (4.0-4.0) | 25.0% |") in summary
    assert "| Hopper-v5 | CAT-SAC (re-run) | not run yet |" in summary


def test_the_danger_summary_reads_each_seed_against_its_own_base_rate(tmp_path):
    """Seeds 2-3 fall more often and have 3x the states: the pooled shares follow them, the
    ratio to the base rate is each seed's, averaged over the seeds."""
    results = _fake_results(tmp_path, second_states=3, second_low=0.1)
    rows = mechanism_report.arm_tables(results, "gym/Walker2d-v5", "catsac")[50000]
    pool = mechanism_report.pooled(rows)
    high = mechanism_report.band_of(pool, "buffer", lambda k: k >= 2)
    assert high["within_10"] == pytest.approx((2 * 10 * 0.5 + 2 * 30 * 0.25) / 80)
    base = pool[("buffer", "all")]["within_10"]
    assert base == pytest.approx((2 * 40 * 0.125 + 2 * 120 * (3 + 2.5) / 40) / 320)
    # per seed: 0.5 / 0.125 = 4.0 (seeds 0, 1) and 0.25 / 0.1375 = 1.82 (seeds 2, 3)
    assert mechanism_report.lift_text(rows, "buffer") == "2.9x (1.8-4.0)"
    assert high["within_10"] / base == pytest.approx(2.33, abs=0.01)  # what pooling would say
    # a seed without a termination has no base rate and counts for nothing
    never = [dict(r, within_10="0") for r in rows if r["seed"] in ("2", "3")]
    assert mechanism_report.lift_text(never, "buffer") == "—"
    assert mechanism_report.lift_text(never + [r for r in rows if r["seed"] == "0"], "buffer") == "4.0x"


def test_the_report_is_the_same_bytes_twice(tmp_path):
    results = _fake_results(tmp_path)
    gym = os.path.join(REPO, "experiments", "results", "gym")
    assert mechanism_report.main(["--results", results, "--gym-results", gym]) == 0
    first = {n: open(os.path.join(results, n), "rb").read()
             for n in ("danger.md", "danger.csv", "arms.md", "curves.png", "danger.png")}
    assert mechanism_report.main(["--results", results, "--gym-results", gym]) == 0
    for name, data in first.items():
        assert open(os.path.join(results, name), "rb").read() == data, name
    arms = first["arms.md"].decode()
    # Table 1's Walker2d-v5 cells, as gym/table1.md has them (last-10 means)
    assert "| Table 1 CAT-SAC | 4 | 759.4 ± 197.9 | 707.6 ± 144.0 | -48% | 0.010 |" in arms
    assert "| CAT-SAC (re-run) | not run yet |" in arms or "| CAT-SAC (re-run) | at " in arms


def test_an_arm_with_a_diverged_program_says_so_in_the_arms_table(tmp_path):
    results = _fake_results(tmp_path)
    first = mechanism.arm_runs("gym/Walker2d-v5", "rev")[0]
    write_campaign_run(results, first, 0.0, (0, 1), [100_000, 150_000], algo="catsac")
    record = {"message": "non-finite values ...", "first_nonfinite_step": 195000,
              "results_to_step": 194000, "pin": first.code}
    with open(os.path.join(campaign.results_dir(results, first), campaign.DIVERGED_FILE), "w") as fh:
        json.dump(record, fh)
    arms = mechanism_report.arms_md(results, os.path.join(REPO, "experiments", "results", "gym"))
    assert ("| CAT-SAC rev: h = H - k | diverged: Walker2d-v5-rev-seeds0-1 from step 195000 "
            "(non-finite values) |") in arms
    assert "| CAT-SAC (re-run) | at 50K" in arms or "| CAT-SAC (re-run) | not run yet" in arms


def test_seeds_to_confirm_is_the_t_tests_with_the_pooled_std():
    """2 seeds against 4: each side's variance weighted by its degrees of freedom."""
    from experiments.reports import aggregate_stats

    a, b = np.array([1.0, 3.0]), np.array([0.0, 2.0, 4.0, 6.0])  # variances (ddof 1) 2 and 20/3
    sd = math.sqrt((1 * 2.0 + 3 * 20 / 3) / 4)  # 5.5, not the unweighted (2 + 20/3) / 2
    n = int(mechanism_report.seeds_to_confirm(a, b))
    assert aggregate_stats.power(n, 1.0, sd) >= 0.8 > aggregate_stats.power(n - 1, 1.0, sd)


def test_the_probability_of_improvement_gives_an_interval_only_where_it_means_something():
    from experiments.reports import aggregate_stats

    two, four = [1.0, 3.0], [0.0, 2.0, 4.0, 6.0]
    # 1 beats 0, 3 beats 0 and 2: 3 of 8 pairs; 2 seeds a side: no interval
    assert aggregate_stats.improvement_text(two, four) == "0.38 (8 pairs)"
    high = [10.0, 11.0, 12.0, 13.0]
    assert aggregate_stats.improvement_text(high, four) == "1.00 (16 pairs)"  # all pairs one way
    mixed = aggregate_stats.improvement_text([1.0, 3.0, 5.0, 7.0], four)  # 10 of 16 pairs
    point, low, hi = (float(x) for x in mixed.replace("[", "").replace("]", "").replace(",", "").split())
    assert point == 0.62 and 0.0 <= low < point < hi <= 1.0  # 0.625 to two places
    zeros = [0.0] * 4  # a sparse task where every seed scores 0: every pair a tie
    assert aggregate_stats.improvement_text(zeros, zeros) == "0.50 (16 pairs)"


def test_the_diagnostic_sacs_evaluations_are_compared_only_where_table1_has_them():
    nan = float("nan")
    ref = [{"seed": 0, "step": s, "eval_return": v} for s, v in ((1000, 1.5), (2000, nan))]
    same = [dict(r) for r in ref]
    assert mechanism_report.identical_evaluations(same, ref) is True  # NaN is NaN's
    other = [dict(ref[0], eval_return=1.5000001), ref[1]]
    assert mechanism_report.identical_evaluations(other, ref) is False
    further = same + [{"seed": 0, "step": 3000, "eval_return": 2.0}]
    assert mechanism_report.identical_evaluations(further, ref) is None  # not there yet


def test_an_arm_is_compared_with_the_same_seeds_of_table1_and_the_diagnostic_sac_bitwise(tmp_path):
    """Two seeds of an arm against 4-seed cells whose seeds 2-3 score higher: the change is
    against seeds 0-1's; the diagnostic SAC, bitwise SAC, says so instead of a test."""
    env, results, gym = "gym/Walker2d-v5", str(tmp_path / "mech"), str(tmp_path / "gym")
    steps = list(range(1000, 200_001, 1000))
    for algo, offset in (("sac", 1000.0), ("catsac", 500.0)):
        for run, seeds in zip(mechanism.table1_reference(env)[algo], ((0, 1), (2, 3)), strict=True):
            write_campaign_run(gym, run, offset + 100.0 * (seeds[0] == 2), seeds, steps, algo=algo)
    write_campaign_run(results, mechanism.arm_runs(env, "rev")[0], 600.0, (0, 1), steps, algo="catsac")
    write_campaign_run(results, mechanism.arm_runs(env, "sacdiag")[0], 1000.0, (0, 1), steps)
    arms = mechanism_report.arms_md(results, gym)

    def row(label):
        return next(line for line in arms.splitlines() if line.startswith(f"| {label} |")).split(" | ")

    # last-10 means at 200K: offset + 10 seed + 195.5; seeds 0-1 of SAC 1200.5, of CAT-SAC 700.5
    rev = row("CAT-SAC rev: h = H - k")
    assert rev[1] == "2" and rev[4] == f"{(800.5 - 1200.5) / 1200.5:+.0%}"
    assert rev[7] == f"{(800.5 - 700.5) / 700.5:+.0%}"
    assert rev[6] == "0.00 (4 pairs)" and rev[9] == "1.00 (4 pairs)"
    assert rev[10].strip(" |") != ""  # a method change: seeds to confirm
    diag = row("SAC (diagnostic X-RND)")
    assert diag[4:7] == ["every evaluation equal", "", ""]
    assert diag[10].strip(" |") == ""  # no method change to confirm
    # against the 4-seed cells the same arm would read otherwise (seeds 2-3 score 100 more)
    assert rev[4] != f"{(800.5 - 1250.5) / 1250.5:+.0%}"


def test_committed_results_regenerate(tmp_path):
    """What is committed under experiments/results/mechanism/ is what the report writes from the
    committed CSVs."""
    committed = mechanism.RESULTS
    copy = tmp_path / "mechanism"
    subprocess.run(["cp", "-r", committed, str(copy)], check=True)
    assert mechanism_report.main(["--results", str(copy)]) == 0
    for name in ("danger.md", "danger.csv", "arms.md"):
        assert open(copy / name, "rb").read() == open(os.path.join(committed, name), "rb").read(), name


def test_a_staged_run_whose_directory_is_gone_is_trained_again_from_its_first_stage(tmp_path):
    """On a new machine the run directories are gone: an unfinished staged run cannot resume,
    so its published stages are done again too (its results and tables from one run), while
    a finished run stays done."""
    run = campaign.Run("r", ("env=fast", "algo=catsac", "seeds=2"), 300)
    stages = [campaign.Task(run, 100), campaign.Task(run, 200), campaign.Task(run, 300)]
    results, runs = tmp_path / "results", tmp_path / "runs"
    out = results / "runs" / "r"
    out.mkdir(parents=True)
    (out / "summary.json").write_text('{"step": 200}')
    (runs / "r").mkdir(parents=True)
    assert [campaign.stage_done(str(results), str(runs), t) for t in stages] == [True, True, False]
    (runs / "r").rmdir()
    assert [campaign.stage_done(str(results), str(runs), t) for t in stages] == [False, False, False]
    assert "left   r" in campaign.plan(stages, str(results), str(runs)).splitlines()[0]
    (out / "summary.json").write_text('{"step": 300}')  # finished: done without its directory
    assert all(campaign.stage_done(str(results), str(runs), t) for t in stages)
