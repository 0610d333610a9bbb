"""The MuJoCo campaign runner (experiments/campaigns/mujoco_campaign.py) on tiny runs of the `fast` env:
stages, skipping, resuming, provenance, stops; and that buffer_size = total_steps changes no
result (what lets the campaign's runs use the smaller buffer)."""

import csv
import dataclasses
import datetime
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from catsac_jax import loop, policy, rundir, train
from catsac_jax.host import cli
from experiments.campaigns import campaign, mujoco_campaign
from tests.helpers import REPO, TINY_ARGS, comparable, miniature_campaign, tiny_config

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

SCRIPT = os.path.join(REPO, "experiments", "campaigns", "mujoco_campaign.py")

TINY_RUN = campaign.Run("fast-catsac", tuple(TINY_ARGS) + ("algo=catsac", "seeds=2"), 400)
TASKS = [campaign.Task(TINY_RUN, 200), campaign.Task(TINY_RUN, 400)]


def _rows(path):
    with open(path, newline="") as fh:
        return comparable(list(csv.DictReader(fh)))


def test_buffer_capacity_changes_no_result(tmp_path, monkeypatch):
    """A buffer that never fills samples only filled slots, so its capacity is invisible:
    metrics.csv is bitwise the same with capacity = total_steps and with a larger one. A small
    refresh block makes the curiosity cache's last block overlap (as 200K slots do)."""
    monkeypatch.setattr(loop, "REFRESH_BLOCK", 64)
    base = dict(env="fast", episode_length=50, learning_starts=100, eval_every=100,
                checkpoint_every=300, curiosity_update_every=50, curiosity_batches=3,
                eval_episodes=2, algo="catsac", seeds=2, total_steps=300,
                curiosity_cache="buffer")
    exact = train.run(tiny_config(**base, buffer_size=300, run_dir=str(tmp_path / "a")),
                      progress=False)
    larger = train.run(tiny_config(**base, buffer_size=1000, run_dir=str(tmp_path / "b")),
                       progress=False)
    assert [r.state.buffer.data.reward.shape[1] for r in (exact, larger)] == [300, 1000]  # [seeds, slots]
    assert _rows(tmp_path / "a" / "metrics.csv") == _rows(tmp_path / "b" / "metrics.csv")


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    """The two-stage tiny campaign run once, then started again with nothing left to do."""
    base = tmp_path_factory.mktemp("campaign")
    results, runs = str(base / "results"), str(base / "runs")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                          text=True).stdout.strip()
    first = campaign.Campaign(TASKS[:1], results, runs).run()
    after_first = campaign.result_step(results, TINY_RUN)
    published_first = sorted(os.listdir(campaign.results_dir(results, TINY_RUN)))
    second = campaign.Campaign(TASKS, results, runs).run()
    out = campaign.results_dir(results, TINY_RUN)
    mtimes = {n: os.stat(os.path.join(out, n)).st_mtime_ns for n in os.listdir(out)}
    again = campaign.Campaign(TASKS, results, runs).run()
    return dict(results=results, runs=runs, out=out, codes=(first, second, again),
                after_first=after_first, published_first=published_first, mtimes=mtimes, head=head)


def test_stages_resume_one_run_and_publish_its_results(staged):
    assert staged["codes"] == (0, 0, 0)
    assert staged["after_first"] == 200
    assert not any(n.endswith(".policy") for n in staged["published_first"])  # not finished yet
    out = staged["out"]
    assert sorted(os.listdir(out)) == ["campaign.json", "config.yaml", "metrics.csv", "seed0.policy",
                                       "seed1.policy", "summary.json"]
    assert rundir.load_config(os.path.join(out, "config.yaml")).total_steps == 400
    assert json.load(open(os.path.join(out, "summary.json")))["step"] == 400
    steps = sorted({int(r["step"]) for r in _rows(os.path.join(out, "metrics.csv"))})
    assert steps == [100, 200, 300, 400]
    record = json.load(open(os.path.join(out, "campaign.json")))
    segments = record["segments"]
    assert [(s["from_step"], s["to_step"], s["exit_code"]) for s in segments] == [(0, 200, 0), (200, 400, 0)]
    assert "run_dir=" in segments[0]["command"] and "resume=" in segments[1]["command"]
    assert record["commits"] == [staged["head"]]  # the commit each segment started with
    assert segments[0]["machine"]["cores"] == os.cpu_count()
    assert record["wall_s"] == pytest.approx(sum(s["wall_s"] for s in segments))


def test_a_finished_run_publishes_its_final_policies(staged):
    run_dir = os.path.join(staged["runs"], TINY_RUN.name)
    obs = np.random.default_rng(0).normal(size=(5, 2)).astype(np.float32)  # `fast`: 2 observations
    for seed in (0, 1):
        path = os.path.join(staged["out"], f"seed{seed}.policy")
        info, _ = policy.read_exported(path)
        assert (info["step"], info["seed"], info["env"]) == (400, seed, "fast")
        np.testing.assert_array_equal(policy.load_exported(path)(obs), policy.load(run_dir, seed=seed)(obs))


def test_staged_run_equals_one_uninterrupted_run(staged, tmp_path):
    cfg, _ = cli.parse_args(list(TINY_RUN.keys) + ["total_steps=400", f"run_dir={tmp_path / 'one'}"])
    train.run(cfg, progress=False)
    assert _rows(os.path.join(staged["out"], "metrics.csv")) == _rows(tmp_path / "one" / "metrics.csv")


def test_finished_tasks_are_skipped(staged):
    out = staged["out"]
    assert {n: os.stat(os.path.join(out, n)).st_mtime_ns for n in os.listdir(out)} == staged["mtimes"]


def test_plan_says_what_is_done_and_what_is_left(staged, tmp_path):
    text = campaign.plan(TASKS, staged["results"], staged["runs"])
    assert text.splitlines()[0].startswith("done   fast-catsac") and "left in all: about 0:00:00" in text
    longer = TASKS + [campaign.Task(TINY_RUN, 1000)]
    line = campaign.plan(longer, staged["results"], staged["runs"]).splitlines()[2]
    assert line.startswith("left   fast-catsac") and "resumes at 400" in line
    fresh = campaign.plan(TASKS, str(tmp_path / "r"), str(tmp_path / "d")).splitlines()
    assert fresh[0].startswith("left") and "starts" in fresh[0]


def test_a_campaign_with_nothing_finished_estimates_from_this_ones_runs(staged, tmp_path,
                                                                        monkeypatch):
    """The ablations' plan, before any of their runs finished, uses Table 1's rates (the
    reference campaign's)."""
    own = campaign.seconds_per_step(staged["results"], TINY_RUN, TASKS)
    other = dataclasses.replace(TINY_RUN, name="fast-other")
    estimate = campaign.seconds_per_step(str(tmp_path), other, [campaign.Task(other, 200)],
                                         reference=((staged["results"], TASKS),))
    assert estimate == own != campaign.DEFAULT_S_PER_STEP["catsac"]
    nothing = ((str(tmp_path / "none"), TASKS),)  # nothing finished anywhere
    assert campaign.seconds_per_step(str(tmp_path), other, [campaign.Task(other, 200)],
                                     reference=nothing) == campaign.DEFAULT_S_PER_STEP["catsac"]


def _finished(results, run, wall_s, steps=200):
    out = campaign.results_dir(str(results), run)
    os.makedirs(out)
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump({"step": steps}, fh)
    with open(os.path.join(out, campaign.CAMPAIGN_FILE), "w") as fh:
        json.dump({"wall_s": wall_s}, fh)


def test_estimates_prefer_the_same_env_then_the_run_itself_then_scale_the_other_kind(tmp_path):
    """Seconds per step, best first: finished runs of the same env and kind; the run's own
    segments; the same env's other kind times the kinds' ratio; the same kind anywhere."""
    results, runs = tmp_path / "r", tmp_path / "d"
    run = {(env, algo): mujoco_campaign._run(f"{env}-{algo}", env, algo, 0, 2, 200)
           for env in ("a", "b") for algo in ("sac", "catsac")}
    tasks = [campaign.Task(r, 200) for r in run.values()]
    rate = lambda env, algo: campaign.seconds_per_step(str(results), run[env, algo], tasks, str(runs))
    _finished(results, run["a", "sac"], 200.0)  # 1 s per step
    _finished(results, run["a", "catsac"], 300.0)  # 1.5
    assert rate("b", "catsac") == 1.5  # only env a has finished runs: the same kind
    _finished(results, run["b", "sac"], 100.0)  # 0.5
    assert rate("b", "catsac") == 0.75  # b's SAC x (CAT-SAC over SAC on a)
    os.makedirs(runs / "b-catsac")
    with open(runs / "b-catsac" / campaign.CAMPAIGN_FILE, "w") as fh:
        json.dump({"segments": [{"from_step": 0, "to_step": campaign.OWN_RATE_STEPS, "wall_s": 7.0},
                                {"from_step": campaign.OWN_RATE_STEPS,
                                 "to_step": 2 * campaign.OWN_RATE_STEPS, "wall_s": 1.0}]}, fh)
    assert rate("b", "catsac") == 8.0 / (2 * campaign.OWN_RATE_STEPS)  # its own segments
    sibling = mujoco_campaign._run("b-catsac-seeds2-3", "b", "catsac", 2, 2, 200)
    _finished(results, sibling, 400.0)
    tasks.append(campaign.Task(sibling, 200))
    assert rate("b", "catsac") == 2.0  # a finished run of the same env and kind
    four = mujoco_campaign._run("b-catsac-seeds0-3", "b", "catsac", 0, 4, 200)
    assert campaign.seconds_per_step(str(results), four, tasks) == 4.0  # twice the runs


def _finished_on(results, run, segments, steps=None):
    """A finished program whose segments ran as `segments` says ([(CPU kind, wall s[, env
    steps])]), `steps` env steps each unless a segment says (None: segments without step
    counts, as a Brax run's, and 200 steps in all)."""
    record, at = [], 0
    for cpu, wall, *own in segments:
        segment = {"machine": {"cpu_kind": cpu}, "wall_s": wall}
        if steps is not None:
            segment.update(from_step=at, to_step=at + (own[0] if own else steps))
            at = segment["to_step"]
        record.append(segment)
    _finished(results, run, sum(s["wall_s"] for s in record), at or 200)
    with open(os.path.join(campaign.results_dir(str(results), run), campaign.CAMPAIGN_FILE), "w") as fh:
        json.dump({"wall_s": sum(s["wall_s"] for s in record), "segments": record}, fh)


def test_estimates_from_another_cpu_kind_are_scaled_by_how_this_one_compares(tmp_path):
    """Rates measured on this CPU kind come first; each other kind's are scaled by its
    cpu_factors entry (from the envs measured on both); runs whose CPU is not recorded are
    not scaled."""
    results, runs, tasks = tmp_path / "r", tmp_path / "d", []

    def finished(env, algo, wall_s, cpu):  # a 2-seed program of 200 steps on CPU kind `cpu`
        run = mujoco_campaign._run(f"{env}-{algo}-{cpu}", env, algo, 0, 2, 200)
        tasks.append(campaign.Task(run, 200))
        _finished_on(results, run, [(cpu, wall_s)]) if cpu else _finished(results, run, wall_s)

    new = {(env, algo): mujoco_campaign._run(f"{env}-{algo}-new", env, algo, 0, 2, 200)
           for env in "abcdf" for algo in ("sac", "catsac")}
    rate = lambda env, algo, cpu: campaign.seconds_per_step(str(results), new[env, algo], tasks,
                                                            str(runs), cpu=cpu)
    factors = lambda cpu: campaign.cpu_factors(campaign._rates(str(results), tasks), cpu)
    finished("a", "sac", 400.0, "slow")  # 2 s per step
    finished("a", "catsac", 600.0, "slow")  # 3
    finished("b", "sac", 200.0, "slow")  # 1
    finished("d", "sac", 2000.0, None)  # 10, CPU not recorded
    assert rate("b", "catsac", "fast") == 1.5 and factors("fast") == {}  # nothing measured on it
    finished("a", "catsac", 200.0, "fast")  # 1 where "slow" measured 3
    assert factors("fast") == {"slow": pytest.approx(1 / 3)}  # none to compare with d's
    assert factors("slow") == {"fast": pytest.approx(3.0)}
    assert rate("b", "catsac", "fast") == pytest.approx(0.5)  # b's SAC x 3/2 on "slow", x 1/3
    assert rate("d", "sac", "fast") == 10.0  # not scaled
    assert rate("b", "catsac", "slow") == 1.5  # "slow"'s own runs first
    finished("c", "catsac", 300.0, "fast")  # 1.5 ("slow" measured no c: the factor stays)
    assert factors("fast") == {"slow": pytest.approx(1 / 3)}
    assert rate("c", "catsac", "slow") == pytest.approx(4.5)  # "fast"'s 1.5 x 3
    finished("b", "sac", 100.0, "fast")  # 0.5 where "slow" measured 1
    assert factors("fast") == {"slow": pytest.approx(6 ** -0.5)}  # the geometric mean of 1/3, 1/2
    assert rate("a", "catsac", "fast") == 1.0  # measured here, not slow's 3 x 6^-0.5
    # "fast" has no ratio of the kinds on one env: "slow"'s b SAC x its ratio (3/2), scaled,
    # before "fast"'s CAT-SAC on other envs
    assert rate("b", "catsac", "fast") == pytest.approx(1.5 * 6 ** -0.5)
    # the run's own segments: on this kind, before the other kinds' finished runs elsewhere
    os.makedirs(runs / "f-catsac-new")
    own = [{"from_step": 0, "to_step": campaign.OWN_RATE_STEPS, "wall_s": 2.0 * campaign.OWN_RATE_STEPS,
            "machine": {"cpu_kind": "slow"}}]
    write = lambda: (runs / "f-catsac-new" / campaign.CAMPAIGN_FILE).write_text(json.dumps({"segments": own}))
    write()
    assert rate("f", "catsac", "fast") == pytest.approx(2.0 * 6 ** -0.5)  # own, on "slow", scaled
    own.append({"from_step": campaign.OWN_RATE_STEPS, "to_step": 2 * campaign.OWN_RATE_STEPS,
                "wall_s": 0.25 * campaign.OWN_RATE_STEPS, "machine": {"cpu_kind": "fast"}})
    write()
    assert rate("f", "catsac", "fast") == 0.25  # own, here


def test_a_run_over_two_cpu_kinds_counts_on_each(tmp_path):
    results = tmp_path / "r"
    run = mujoco_campaign._run("e-sac", "e", "sac", 0, 2, 200)
    steps = campaign.OWN_RATE_STEPS
    # 2 s per step on "slow"; 1 s on "fast" over two segments; a "tiny" one too short to count
    _finished_on(results, run, [("slow", 2.0 * steps), ("fast", 0.5 * steps), ("fast", 1.5 * steps),
                                ("tiny", 0.1 * steps, 100)], steps=steps)
    tasks = [campaign.Task(run, 3 * steps + 100)]
    rates = campaign._rates(str(results), tasks)
    assert sorted(rates) == [("e", "sac", 1.0, "fast"), ("e", "sac", 2.0, "slow")]
    assert campaign.cpu_factors(rates, "fast") == {"slow": 0.5}
    fresh = dataclasses.replace(run, name="e-sac-new")
    assert campaign.seconds_per_step(str(results), fresh, tasks, cpu="fast") == 1.0
    assert campaign.seconds_per_step(str(results), fresh, tasks, cpu="other") == 1.5  # both, unscaled


def test_a_same_env_rate_from_the_table1_campaign_beats_another_envs_from_this_one(tmp_path):
    """An ablation on env b, before any of its own kind finished: Table 1's b runs say more
    about it than this campaign's finished runs on env a."""
    table1, results = tmp_path / "table1", tmp_path / "r"
    a = mujoco_campaign._run("a-catsac", "a", "catsac", 0, 2, 200)
    b1 = mujoco_campaign._run("b-catsac", "b", "catsac", 0, 2, 200)
    ablation = dataclasses.replace(b1, name="b-ablation", keys=b1.keys + ("rev=true",))
    _finished(table1, b1, 600.0)  # 3 s per step
    _finished(results, a, 200.0)  # 1
    tasks = [campaign.Task(a, 200), campaign.Task(ablation, 200)]
    assert campaign.seconds_per_step(str(results), ablation, tasks, str(tmp_path / "d"),
                                     ((str(table1), [campaign.Task(b1, 200)]),)) == 3.0
    # several reference campaigns are pooled
    b2 = mujoco_campaign._run("b-catsac-seeds2-3", "b", "catsac", 2, 2, 200)
    _finished(tmp_path / "other", b2, 200.0)  # 1 s per step
    for first, second in ((str(tmp_path / "other"), [campaign.Task(b2, 200)]),
                          (str(table1), [campaign.Task(b1, 200)])), \
            ((str(table1), [campaign.Task(b1, 200)]), (str(tmp_path / "other"), [campaign.Task(b2, 200)])):
        assert campaign.seconds_per_step(str(results), ablation, tasks, str(tmp_path / "d"),
                                         (first, second)) == 2.0  # (3 + 1) / 2


def test_finish_by_reads_a_clock_time_or_an_iso_time_and_refuses_the_past():
    """HH:MM is its next occurrence (a session that ends after midnight types 01:20 at 23:00);
    an ISO time names its day, so a past one is refused."""
    now = datetime.datetime(2026, 12, 18, 23, 0).timestamp()  # local time
    at = lambda *dhm: datetime.datetime(2026, 12, *dhm).timestamp()
    assert campaign.finish_by_time("23:50", now) == at(18, 23, 50)
    assert campaign.finish_by_time("01:20", now) == at(19, 1, 20)
    assert campaign.finish_by_time("23:00", now) == at(19, 23, 0)  # now itself: tomorrow's
    assert campaign.finish_by_time("2026-12-18T23:30", now) == at(18, 23, 30)
    with pytest.raises(ValueError, match="already past"):
        campaign.finish_by_time("2026-12-18T22:59", now)
    for bad in ("25:00", "noon", "12:xx"):
        with pytest.raises(ValueError, match="is not a time"):
            campaign.finish_by_time(bad, now)


def test_finish_by_starts_only_what_fits_the_first_in_order(tmp_path, monkeypatch):
    """Tasks whose estimate does not fit are left (with their run's later stages); the rest
    run in order; the campaign then says what is left and exits 0."""
    long, short, other = (campaign.Run(n, (), 400) for n in ("long", "short", "other"))
    tasks = [campaign.Task(long, 200), campaign.Task(short, 400), campaign.Task(long, 400),
             campaign.Task(other, 400)]
    estimate = {"long": 3600.0, "short": 60.0, "other": 120.0}
    monkeypatch.setattr(campaign, "seconds_left", lambda task, *a, **k: estimate[task.run.name])
    ran = []
    monkeypatch.setattr(campaign.Campaign, "_ours", lambda self, task: ran.append(task) or 0)
    log = tmp_path / "log"
    with open(log, "w") as fh:
        runner = campaign.Campaign(tasks, str(tmp_path / "r"), str(tmp_path / "d"), fh,
                                   finish_by=time.time() + 1800)
        assert runner.run() == 0
    assert ran == [tasks[1], tasks[3]]
    said = log.read_text()
    assert "nothing else fits before" in said and "1 program(s) left, the first long (about 1:00:00)" in said
    assert "campaign is complete" not in said
    text = campaign.plan(tasks, str(tmp_path / "r"), str(tmp_path / "d"), time.time() + 1800)
    assert [line.endswith("fits") for line in text.splitlines()[:4]] == [False, True, False, True]
    assert '2 task(s) fit ("fits"), about 0:03:00' in text


def test_finish_by_stops_the_running_trainer_with_a_checkpoint(tmp_path, monkeypatch):
    """At the --finish-by time the running trainer gets a SIGINT (it checkpoints and exits
    130); the campaign says so and exits 0, since it did what was asked."""
    monkeypatch.setattr(campaign, "seconds_left", lambda *a, **k: 0.0)
    monkeypatch.setattr(campaign, "FIT_START_S", 0.0)
    codes = []

    def fake_train(self, task):
        codes.append(self._relay(self._child([sys.executable, "-c", FAKE_TRAINER, "hear"])))
        return codes[-1]

    monkeypatch.setattr(campaign.Campaign, "_ours", fake_train)
    log = tmp_path / "log"
    with open(log, "w") as fh:
        runner = campaign.Campaign([campaign.Task(TINY_RUN, 200)], str(tmp_path / "r"),
                                   str(tmp_path / "d"), fh, finish_by=time.time() + 1.5)
        assert runner.run() == 0
    assert codes == [130]
    said = log.read_text()
    assert "stopped: SIGINT at step 1: checkpoint saved" in said
    assert "(--finish-by): stopped with a checkpoint; start the campaign again" in said
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # no alarm left behind


def test_a_trainer_killed_by_a_signal_is_named_as_such(tmp_path, monkeypatch):
    """exit -9 is a SIGKILL, which on a machine short of memory is the kernel's: said in
    words, with where to look and that the run resumes."""
    kill_self = "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"
    monkeypatch.setattr(campaign.Campaign, "_ours",
                        lambda self, task: self._relay(self._child([sys.executable, "-c", kill_self])))
    log = tmp_path / "log"
    with open(log, "w") as fh:
        runner = campaign.Campaign([campaign.Task(TINY_RUN, 200)], str(tmp_path / "r"),
                                   str(tmp_path / "d"), fh)
        assert runner.run() == 1
    assert ("fast-catsac failed (killed by SIGKILL: by the kernel's out-of-memory killer if no "
            "one sent it (`dmesg` says); the run resumes from its last checkpoint): the campaign "
            "stops here") in log.read_text()
    assert campaign.exit_text(1) == "exit 1"
    assert campaign.exit_text(-signal.SIGTERM) == "killed by SIGTERM"


def test_plan_into_a_closed_pipe_exits_quietly(tmp_path):
    """`--plan | head`: the reader leaves before the plan is written; no traceback."""
    args = [sys.executable, SCRIPT, "--plan", "--results", str(tmp_path / "r"), "--runs", str(tmp_path / "d")]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # long before the interpreter has started
    assert proc.wait(timeout=60) == 0
    assert proc.stderr.read() == ""


DRIVER = """
import os, sys
sys.path.insert(0, os.path.dirname(sys.argv[1]))
from experiments.campaigns import campaign as c
run = c.Run("fast-sac", tuple(sys.argv[4:]) + ("algo=sac", "seeds=2"), 1200)
sys.exit(c.Campaign([c.Task(run, 1200)], sys.argv[2], sys.argv[3]).run())
"""


def test_sigint_stops_the_run_with_a_checkpoint_and_the_next_start_finishes_it(tmp_path):
    results, runs = str(tmp_path / "results"), str(tmp_path / "runs")
    keys = [k for k in TINY_ARGS if not k.startswith("checkpoint_every=")] + ["checkpoint_every=1000"]
    args = [sys.executable, "-c", DRIVER, SCRIPT, results, runs, *keys]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:  # stop once the run is training
        if "step 300/1200" in line:
            proc.send_signal(signal.SIGINT)
            break
    out = proc.stdout.read()
    assert proc.wait(timeout=300) == 130, out
    assert "stopped by SIGINT" in out and "checkpoint saved" in out
    run = campaign.Run("fast-sac", (), 1200)
    stopped_at = campaign.run_step(runs, run)
    assert 300 <= stopped_at < 1200  # the trainer checkpointed where it stopped, not killed
    assert campaign.result_step(results, run) == 0  # nothing published for an unfinished run
    start = time.time()
    assert subprocess.run(args, cwd=REPO, capture_output=True, timeout=600).returncode == 0
    assert time.time() - start < 600
    assert campaign.result_step(results, run) == 1200
    record = json.load(open(os.path.join(campaign.results_dir(results, run), "campaign.json")))
    assert [s["exit_code"] for s in record["segments"]] == [130, 0]
    assert record["segments"][1]["from_step"] == stopped_at


# A trainer's stop protocol (catsac_jax.host.stops) in miniature: "lose" drops the first SIGINT
# silently, as a KeyboardInterrupt raised inside a garbage-collector callback in a real
# trainer's start-up is dropped; "hear" says it is stopping at once and prints one more
# progress line (its chunk's end) well after the signal. A second SIGINT to one that heard
# the first kills it (137), as it would a real trainer.
FAKE_TRAINER = """
import signal, sys, time
mode, heard = sys.argv[1], []
def handle(signum, frame):
    heard.append(signum)
    if mode == "lose" and len(heard) == 1:
        return
    if mode == "hear" and len(heard) == 2:
        print("killed", flush=True)
        sys.exit(137)
    print("SIGINT: stopping after the current chunk with a checkpoint", flush=True)
signal.signal(signal.SIGINT, handle)
start = time.monotonic()
while time.monotonic() - start < 30:
    stopping = len(heard) == (2 if mode == "lose" else 1)
    if stopping and mode == "hear":
        time.sleep(3)
    print(f"step {int(1000 * (time.monotonic() - start))}/30000", flush=True)
    if stopping:
        print("stopped: SIGINT at step 1: checkpoint saved", flush=True)
        sys.exit(130)
    time.sleep(0.2)
sys.exit(1)
"""


@pytest.mark.parametrize("mode, resent", [("lose", True), ("hear", False)])
def test_a_stop_signal_the_trainer_did_not_hear_is_sent_again_once(tmp_path, capsys, mode, resent):
    """The runner sends the signal again only to a trainer that goes on training without a
    word of stopping; one that heard it is left to finish its chunk (a second would kill it)."""
    import threading

    runner = campaign.Campaign([], str(tmp_path / "results"), str(tmp_path / "runs"))
    proc = runner._child([sys.executable, "-c", FAKE_TRAINER, mode])
    threading.Timer(1.0, runner._on_signal, (signal.SIGINT, None)).start()
    lines: list[str] = []
    assert runner._relay(proc, lines) == 130, lines
    assert lines[-1].startswith("stopped: SIGINT") and "killed" not in lines
    assert ("as if it had not heard the SIGINT: sent again" in capsys.readouterr().out) == resent
    assert lines.count("SIGINT: stopping after the current chunk with a checkpoint") == 1


def _miniature_campaign(log, sighup, stdout):
    return miniature_campaign(log, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stdout,
                              preexec_fn=lambda: signal.signal(signal.SIGHUP, sighup))


def _wait_for(log, text, timeout=60.0):
    end = time.monotonic() + timeout
    while not (log.exists() and text in log.read_text()):
        assert time.monotonic() < end, f"{text!r} not in the log: {log.read_text()}"
        time.sleep(0.05)


def test_a_closed_terminal_stops_the_campaign_as_sigterm_would(tmp_path):
    """The terminal closes (writes to it fail with EIO, then SIGHUP, twice: from the kernel and
    from the shell): the trainer, in its own session, hears of it once from the campaign, as a
    SIGTERM (pinned trainers' code may not know SIGHUP), stops with a checkpoint, and the
    campaign records that and exits 129. Killed at once, it would leave the trainer writing
    into a closed pipe and no record of the segment; taking the second SIGHUP for a second
    Ctrl-C, or passing SIGHUP on, it would kill the trainer."""
    log = tmp_path / "log"
    terminal, tty = os.openpty()
    proc = _miniature_campaign(log, signal.SIG_DFL, tty)
    os.close(tty)
    try:
        _wait_for(log, "step 3/300")
    finally:
        os.close(terminal)
    proc.send_signal(signal.SIGHUP)
    time.sleep(0.05)
    proc.send_signal(signal.SIGHUP)
    assert proc.wait(timeout=60) == 128 + signal.SIGHUP
    said = log.read_text()
    assert "stopped: SIGTERM at step 1: checkpoint saved" in said
    assert "trainer exit 143" in said
    assert said.rstrip().endswith("stopped by SIGHUP: start the campaign again to continue")


def test_under_nohup_sighup_leaves_the_campaign_running(tmp_path):
    log = tmp_path / "log"
    proc = _miniature_campaign(log, signal.SIG_IGN, subprocess.DEVNULL)
    _wait_for(log, "step 3/300")
    proc.send_signal(signal.SIGHUP)
    _wait_for(log, "step 13/300")  # a second later it still trains
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 128 + signal.SIGINT
    said = log.read_text()
    assert "SIGHUP" not in said and "stopped: SIGINT at step 1: checkpoint saved" in said


def test_a_program_that_diverges_is_published_as_such_and_the_campaign_goes_on(tmp_path, capsys):
    """A trainer that stops on non-finite values would diverge again on every resume: its
    results so far are published with diverged.json, its later stages are skipped (now and at
    the next start) and the next program trains, where the campaign used to stop there."""
    results, runs = str(tmp_path / "results"), str(tmp_path / "runs")
    keys = tuple(a for a in TINY_ARGS if not a.startswith("lr="))
    exploding = campaign.Run("fast-exploding", keys + ("algo=sac", "seeds=1", "lr=1e30"), 400)
    calm = campaign.Run("fast-calm", keys + ("algo=sac", "seeds=1"), 200)
    tasks = [campaign.Task(exploding, 200), campaign.Task(exploding, 400), campaign.Task(calm, 200)]
    assert campaign.Campaign(tasks, results, runs).run() == 0
    said = capsys.readouterr().out
    assert "fast-exploding diverged (non-finite from step 101): its results to step 100" in said
    assert "the campaign is complete" in said
    out = campaign.results_dir(results, exploding)
    record = json.load(open(os.path.join(out, campaign.DIVERGED_FILE)))
    assert (record["first_nonfinite_step"], record["results_to_step"]) == (101, 100)
    assert record["message"].startswith("non-finite values in seed(s) 0 from env step 101")
    assert (record["runs"], record["checkpoint_step"]) == (["0"], 0)  # the trainer's, kept
    assert {"config.yaml", "metrics.csv", campaign.CAMPAIGN_FILE} <= set(os.listdir(out))
    segments = json.load(open(os.path.join(out, campaign.CAMPAIGN_FILE)))["segments"]
    assert [s["exit_code"] for s in segments] == [1]  # trained once: the 400K stage was skipped
    assert campaign.result_step(results, calm) == 200
    assert campaign.Campaign(tasks, results, runs).run() == 0  # nothing left to do
    assert "fast-exploding: -m catsac_jax.train" not in capsys.readouterr().out
    plan = campaign.plan(tasks, results, runs).splitlines()
    assert plan[0].startswith("diverged fast-exploding") and "non-finite from step 101" in plan[0]
    assert plan[1].startswith("diverged fast-exploding") and plan[2].startswith("done")
    # pinned since to other code, the program trains again (here: refused, its directory
    # having trained with this checkout)
    repinned = dataclasses.replace(exploding, code="0" * 40)
    assert campaign.diverged(results, repinned) is None
    assert not campaign.stage_done(results, runs, campaign.Task(repinned, 200))


def test_a_run_started_with_other_code_than_its_pin_is_not_resumed(tmp_path, monkeypatch, capsys):
    """A program whose pin changed after its run directory trained: resuming it would train one
    run with two codes. Refused in one line naming both commits, the directory untouched."""
    runs = tmp_path / "runs"
    pinned = dataclasses.replace(TINY_RUN, code="b" * 40)
    run_dir = runs / pinned.name
    run_dir.mkdir(parents=True)
    segment = {"commit": "a" * 40, "wall_s": 1.0, "exit_code": 0, "from_step": 0, "to_step": 200}
    (run_dir / campaign.CAMPAIGN_FILE).write_text(json.dumps({"segments": [segment]}))
    monkeypatch.setattr(campaign, "code_tree", lambda code, runs: (code, str(tmp_path)))
    runner = campaign.Campaign([], str(tmp_path / "results"), str(runs))
    assert runner._ours(campaign.Task(pinned, 400)) == 1
    said = capsys.readouterr().out
    assert (f"{run_dir} trained with commit {'a' * 40}, and the program is now pinned to "
            f"{'b' * 40}: one run, one code; move the directory away") in said
    assert sorted(os.listdir(run_dir)) == [campaign.CAMPAIGN_FILE]

    class Resumed(Exception):
        pass

    def started(self, proc, lines=None):
        raise Resumed(proc.args)

    monkeypatch.setattr(campaign.Campaign, "_child", lambda self, cmd, **kw: type("P", (), {"args": cmd})())
    monkeypatch.setattr(campaign.Campaign, "_relay", started)
    segment["commit"] = "b" * 40  # the same code: resumed
    (run_dir / campaign.CAMPAIGN_FILE).write_text(json.dumps({"segments": [segment]}))
    with pytest.raises(Resumed) as resumed:
        runner._ours(campaign.Task(pinned, 400))
    assert f"resume={run_dir}" in resumed.value.args[0]
    os.remove(run_dir / campaign.CAMPAIGN_FILE)  # no record yet (stopped in its first segment)
    with pytest.raises(Resumed):
        runner._ours(campaign.Task(pinned, 400))


def test_a_pinned_run_trains_with_its_commits_code(tmp_path, staged):
    """A run pinned to a commit trains with catsac_jax/ extracted from it (here HEAD, into the
    run directories' .code/, once), whatever the checkout holds, and records that commit; a
    commit not in the repository stops the campaign with one line before anything is written."""
    pinned = dataclasses.replace(TINY_RUN, name="fast-pinned", code=staged["head"][:7])
    results, runs = str(tmp_path / "r"), str(tmp_path / "d")
    commit, tree = campaign.code_tree(pinned.code, runs)
    assert (commit, tree) == (staged["head"], os.path.join(runs, ".code", staged["head"]))
    with open(os.path.join(tree, "catsac_jax", "__init__.py"), "a") as fh:  # proof of import
        fh.write("\nimport pathlib\npathlib.Path(__file__).with_name('imported').touch()\n")
    assert campaign.Campaign([campaign.Task(pinned, 200)], results, runs).run() == 0
    assert os.path.exists(os.path.join(tree, "catsac_jax", "imported"))  # the extracted tree ran
    record = json.load(open(os.path.join(campaign.results_dir(results, pinned), "campaign.json")))
    assert record["commits"] == [staged["head"]]
    assert campaign.result_step(results, pinned) == 200
    bogus = dataclasses.replace(pinned, name="fast-bogus", code="0" * 40)
    assert campaign.Campaign([campaign.Task(bogus, 200)], results, runs).run() == 1
    assert not os.path.exists(os.path.join(runs, "fast-bogus"))
    assert not os.path.exists(os.path.join(runs, ".code", "0" * 40))


FAKE_REPORT = """
import os, sys
out = os.path.join(sys.argv[1], "table.md")
if os.path.exists(os.path.join(sys.argv[1], "fail")):
    sys.exit("error: no table today")
with open(out, "a") as fh:
    fh.write("a row\\n")
print("wrote", out)
"""


def test_each_finished_program_rewrites_and_commits_the_report(tmp_path, monkeypatch):
    """After a program finishes, the report command runs on the results and the files it
    wrote are committed with them; a failing report is said and the campaign goes on."""
    results = tmp_path / "results"
    results.mkdir()
    git = lambda *args: subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
                                       cwd=results, capture_output=True, text=True, check=True).stdout
    git("init", "-q")
    git("commit", "-q", "--allow-empty", "-m", "start")
    (tmp_path / "report.py").write_text(FAKE_REPORT)
    report = [sys.executable, str(tmp_path / "report.py"), str(results)]
    (tmp_path / "second.py").write_text(FAKE_REPORT.replace("fail", "never").replace("table.md", "second.md"))
    second = [sys.executable, str(tmp_path / "second.py"), str(results)]
    for who in ("AUTHOR", "COMMITTER"):  # the campaign's own commits, on any machine
        monkeypatch.setenv(f"GIT_{who}_NAME", "t")
        monkeypatch.setenv(f"GIT_{who}_EMAIL", "t@t")
    log = tmp_path / "log"
    with open(log, "w") as fh:
        one = campaign.Campaign([], str(results), str(tmp_path / "d"), fh, commit=True,
                                reports=[(report, "make mujoco-report"), (second, "make second")])
        one._refresh_report(TINY_RUN)
        (results / "fail").write_text("")
        one._refresh_report(TINY_RUN)
    assert git("log", "--format=%s").splitlines() == ["mujoco report after fast-catsac"] * 2 + ["start"]
    assert git("show", "--format=", "--name-only", "HEAD~1").split() == ["second.md", "table.md"]
    assert git("show", "--format=", "--name-only", "HEAD").split() == ["second.md"]  # the other failed
    said = log.read_text()
    assert "report rewritten after fast-catsac: 1 files (`make mujoco-report`)" in said
    assert said.count("report rewritten after fast-catsac: 1 files (`make second`)") == 2
    assert "the report failed (exit 1): error: no table today; run `make mujoco-report` by hand" in said


def test_finish_by_lets_a_running_report_finish(tmp_path):
    """The --finish-by time during the report (seconds long) stops the campaign after it, not
    the report: the committed tables stay in step with the committed runs."""
    import threading

    results = tmp_path / "results"
    results.mkdir()
    (tmp_path / "report.py").write_text("import time\ntime.sleep(1.0)\n" + FAKE_REPORT)
    log = tmp_path / "log"
    with open(log, "w") as fh:
        (tmp_path / "second.py").write_text(FAKE_REPORT.replace("table.md", "second.md"))
        runner = campaign.Campaign([], str(results), str(tmp_path / "d"), fh, finish_by=time.time(),
                                   reports=[([sys.executable, str(tmp_path / "report.py"), str(results)],
                                             "make mujoco-report"),
                                            ([sys.executable, str(tmp_path / "second.py"), str(results)],
                                             "make second")])
        threading.Timer(0.3, runner._on_finish_by, (signal.SIGALRM, None)).start()
        runner._refresh_report(TINY_RUN)
    said = log.read_text()
    assert "report rewritten after fast-catsac: 1 files" in said
    assert (results / "table.md").read_text() == "a row\n"
    # the next report does not start once the campaign is stopping
    assert "not rewritten after fast-catsac (stopping): run `make second` by hand" in said
    assert not (results / "second.md").exists()
    assert runner.reached_finish_by and runner.stop_signal == signal.SIGINT


def test_a_failing_run_stops_the_campaign(tmp_path):
    bad = campaign.Run("bad", ("env=fast", "lr=-1"), 100)
    never = campaign.Run("never", tuple(TINY_ARGS), 100)
    tasks = [campaign.Task(bad, 100), campaign.Task(never, 100)]
    assert campaign.Campaign(tasks, str(tmp_path / "r"), str(tmp_path / "d")).run() == 1
    assert not os.path.exists(tmp_path / "d" / "never") and not os.path.exists(tmp_path / "r")


def test_table1_programs_cover_seeds_0_to_3_and_differ_only_in_algo():
    sac, catsac = (mujoco_campaign.table1_runs("hopper", algo) for algo in ("sac", "catsac"))
    for s, c in zip(sac, catsac, strict=True):
        assert set(s.keys) ^ set(c.keys) == {"algo=sac", "algo=catsac"}
    seeds = []
    for run in sac:
        cfg, _ = cli.parse_args(list(run.keys))  # valid trainer keys
        assert (cfg.env, cfg.algo, cfg.buffer_size, cfg.backend) == ("hopper", "sac", 200_000, "mjx")
        seeds += range(cfg.seed, cfg.seed + cfg.seeds)
    assert seeds == [0, 1, 2, 3]
    names = [t.run.name for t in mujoco_campaign.TASKS]
    assert len(names) == len(set(names)) == 3 + 4 * 2 * 2 + 2  # baseline, Brax, te3, 16, bf16
    # Every program of an env trains with its env's code (halfcheetah's keep the evaluation its
    # first ones had); the baseline check runs the checkout.
    pinned = {t.run.name: t.run.code for t in mujoco_campaign.TASKS if getattr(t.run, "code", "")}
    assert set(pinned) == {n for n in names if n.split("-")[0] in mujoco_campaign.ENVS}
    for name, code in pinned.items():
        assert code == mujoco_campaign.PINNED_CODE[name.split("-")[0]]
    assert set(mujoco_campaign.PINNED_CODE) == set(mujoco_campaign.ENVS)
    shallow = campaign._git("rev-parse", "--is-shallow-repository") == "true"
    for code in set(mujoco_campaign.PINNED_CODE.values()):  # whole commits of this repository
        assert shallow or campaign._git("rev-parse", "--verify", "--quiet", f"{code}^{{commit}}") == code
    te3 = mujoco_campaign.BASELINE_TE3
    assert set(te3.keys) ^ set(mujoco_campaign.BASELINE.keys) == {"target_entropy=-3"}
    assert cli.parse_args(list(te3.keys))[0].target_entropy == -3.0


def test_bf16_checks_differ_from_table1_only_in_precision_and_seeds():
    """Each bf16 run follows its env's Table 1 cell and trains the same experiment as seeds 0-3
    of the float32 CAT-SAC programs (seed i of a program is the 1-seed run of seed i)."""
    names = [t.run.name for t in mujoco_campaign.TASKS]
    for env in mujoco_campaign.BF16_ENVS:
        run = mujoco_campaign.bf16_run(env)
        assert names.index(run.name) == max(names.index(r.name) for a in mujoco_campaign.ALGOS
                                            for r in mujoco_campaign.table1_runs(env, a)) + 1
        float32 = mujoco_campaign.table1_runs(env, "catsac")[0]
        differ = set(run.keys) ^ set(float32.keys)
        assert differ == {"precision=bfloat16", "seeds=4", "seeds=2"}
        cfg, _ = cli.parse_args(list(run.keys))
        assert (cfg.precision, cfg.seed, cfg.seeds, cfg.buffer_size) == ("bfloat16", 0, 4, 200_000)
        assert run.name == f"{env}-catsac-bf16-seeds0-3"
        assert run.total_steps == 100_000


@pytest.mark.parametrize("name", ["mujoco_campaign", "ablations_campaign", "gym_campaign",
                                  "sim_to_sim_campaign", "mechanism_campaign"])
def test_each_campaigns_report_commands_parse(name, tmp_path, monkeypatch):
    """The report commands a campaign runs after each finished program (its own, and the
    other reports it refreshes) take the arguments it gives them: a command that refused its
    options would only be seen after hours of training."""
    import argparse
    import importlib
    import runpy

    made = {}

    class Recorded:
        def __init__(self, *args, **kwargs):
            made.update(kwargs)

        def run(self):
            return 0

    monkeypatch.setattr(campaign, "Campaign", Recorded)
    module = importlib.import_module(f"experiments.campaigns.{name}")
    assert module.main(["--runs", str(tmp_path / "runs")]) == 0
    assert made["reports"] and all(by_hand.startswith("make ") for _, by_hand in made["reports"])

    class Parsed(Exception):
        pass

    parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        parse(self, args, namespace)  # SystemExit(2) for an option the script does not take
        raise Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    # ...and so do its analyses (`command RUN_DIR --step S --out FILE`)
    analyses = [command + ["RUN_DIR", "--step", "1000", "--out", "x.csv"]
                for command, _ in made.get("analyses") or []]
    assert bool(analyses) == (name == "mechanism_campaign")
    for argv in [a for a, _ in made["reports"]] + analyses:
        monkeypatch.setattr(sys, "argv", argv[1:])
        with pytest.raises(Parsed):
            runpy.run_path(argv[1], run_name="__main__")


def test_a_publish_whose_copy_fails_leaves_the_old_results_and_no_staging_folder(tmp_path):
    out, sources = tmp_path / "results" / "prog", tmp_path / "run"
    sources.mkdir()
    (sources / "metrics.csv").write_text("new\n")
    campaign._publish({"metrics.csv": str(sources / "metrics.csv")}, str(out))
    (sources / "metrics.csv").write_text("newer\n")
    with pytest.raises(OSError):  # a source gone mid-publish, as a failed copy
        campaign._publish({"metrics.csv": str(sources / "metrics.csv"),
                           "summary.json": str(sources / "summary.json")}, str(out))
    assert sorted(os.listdir(tmp_path / "results")) == ["prog"]  # no prog.incomplete
    assert (out / "metrics.csv").read_text() == "new\n"
