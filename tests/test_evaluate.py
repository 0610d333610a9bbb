"""`python -m catsac_jax.evaluate`: a finished run's own evaluations replayed exactly, the
statistics against the episodes, another env, sampled actions, exported files, refusals."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from catsac_jax import evaluate, policy, rundir, train
from tests.helpers import TINY, cli_env, main_in_process, tiny_config

pytestmark = pytest.mark.slow  # trains a tiny run

ENV = "tests.user_envs:make_falling_point"  # episodes of their own lengths, float rewards
EPISODES = 4


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished CAT-SAC run of 3 seeds (on 2 devices: padded with a copy of the last, as
    the evaluation then is too), evaluated every 100 steps on 4 episodes, with its checkpoints
    at 100, 200 and 300."""
    cfg = tiny_config(**{**TINY, "env": ENV, "algo": "catsac", "seeds": 3, "total_steps": 300,
                         "checkpoint_every": 100, "eval_episodes": EPISODES,
                         "episode_length": 40,
                         "run_dir": str(tmp_path_factory.mktemp("evaluate") / "run")})
    return train.run(cfg, progress=False)


def _evaluate(*args):
    return main_in_process(evaluate.main, args)


def _report(out_text):
    path = out_text.strip().splitlines()[-1].removeprefix("wrote ")
    with open(path) as fh:
        return path, json.load(fh)


def test_evaluate_replays_the_runs_own_evaluations_exactly(run):
    rows = rundir.read_metrics(run.run_dir)
    for step in (300, 200):
        code, out, err = _evaluate(run.run_dir, f"episodes={EPISODES}",
                                   *([] if step == 300 else [f"step={step}"]))
        assert code == 0, err
        path, report = _report(out)
        name = f"step{step}_{ENV.replace(':', '-')}_{EPISODES}ep.json"
        assert path == os.path.join(run.run_dir, "eval", name)
        assert report["step"] == step and report["episodes"] == EPISODES
        assert [r["seed"] for r in report["runs"]] == [0, 1, 2]
        trained = {r["seed"]: r for r in rows if r["step"] == step}
        for r in report["runs"]:
            assert r["return"]["mean"] == trained[r["seed"]]["eval_return"]  # bitwise
            assert r["return"]["std"] == trained[r["seed"]]["eval_return_std"]
    returns = [x for r in report["runs"] for x in r["returns"]]
    assert len(set(returns)) > 1  # the episodes differ: the replay is not trivially equal


def test_statistics_are_those_of_the_episodes(run):
    code, out, err = _evaluate(run.run_dir, "episodes=50", "seed=1")
    assert code == 0, err
    _, report = _report(out)
    (r,) = report["runs"]
    returns, lengths = np.array(r["returns"], np.float32), np.array(r["lengths"])
    assert len(returns) == 50 and r["seed"] == 1
    # 1 - x^2 / 2 per step alive, |x| <= 1 until the step it fell
    assert np.all((0.5 * lengths - 1 <= returns) & (returns <= lengths))
    assert np.all((lengths >= 1) & (lengths <= 40)) and len(set(lengths)) > 1
    assert r["return"]["mean"] == float(np.mean(returns))
    assert r["return"]["median"] == float(np.median(returns))
    assert (r["return"]["min"], r["return"]["max"]) == (returns.min(), returns.max())
    assert r["return"]["std"] == float(np.std(returns))  # ddof 0, as every "+-" of the project
    assert r["length"]["max"] == lengths.max() and r["length"]["median"] == np.median(lengths)
    assert (r["length"]["mean"], r["length"]["std"], r["length"]["min"]) == (
        float(np.mean(lengths)), float(np.std(lengths)), float(lengths.min()))
    assert lengths.min() <= r["length"]["ci95"][0] < r["length"]["mean"] < r["length"]["ci95"][1]
    # A percentile bootstrap, not mean +- 1.96 standard errors: on a skewed sample (one
    # success in 50) the resampled means are 2k, k ~ Binomial(50, 1/50), so the interval is
    # [0, 6] exactly, where the normal one would reach below 0 ([-1.9, 5.9]).
    skewed = np.array([0.0] * 49 + [100.0])
    assert evaluate.bootstrap_interval(skewed) == (0.0, 6.0)
    low, high = r["return"]["ci95"]
    assert returns.min() <= low < r["return"]["mean"] < high <= returns.max()
    # The interval is a percentile bootstrap: its width is about 2 x 1.96 standard errors.
    sem = returns.std() / np.sqrt(len(returns))
    assert 0.8 * 3.92 * sem < high - low < 1.2 * 3.92 * sem
    assert f"seed 1: return {np.mean(returns):.2f} +- {np.std(returns):.2f}" in out


def test_other_episodes_sampled_actions_and_an_exported_file(run, tmp_path):
    def returns_of(*args):
        code, out, err = _evaluate(run.run_dir, "seed=0", "episodes=8", *args)
        assert code == 0, err
        path, report = _report(out)
        return path, report["runs"][0]["returns"]

    path, own = returns_of()
    assert returns_of() == (path, own)  # deterministic
    path_seeded, seeded = returns_of("eval_seed=3")
    assert path.endswith("_8ep_seed0.json")
    assert path_seeded.endswith("_8ep_seed0_evalseed3.json") and seeded != own
    path_sampled, sampled = returns_of("eval_seed=3", "deterministic=false")
    assert path_sampled.endswith("_8ep_seed0_sampled_evalseed3.json") and sampled != seeded
    assert returns_of("eval_seed=3", "deterministic=false")[1] == sampled  # a fixed key
    # The sampled actions are the policy's own: with its std at the floor (log_std -20) they
    # are its deterministic actions to float32's precision, which noise that ignored the
    # policy's log_std would not give.
    from flax import serialization

    policy.export(run.run_dir, str(tmp_path / "sure.policy"), seed=0)
    info, params = policy.read_exported(str(tmp_path / "sure.policy"))
    head = params["params"]["MLP_0"][f"Dense_{len(info['hidden'])}"]
    act_dim = info["act_dim"]
    head["kernel"], head["bias"] = np.array(head["kernel"]), np.array(head["bias"])
    head["kernel"][:, act_dim:] = 0.0
    head["bias"][act_dim:] = -20.0
    (tmp_path / "sure.policy").write_bytes(serialization.msgpack_serialize(
        {"info": info, "params": params}))
    code, out, err = _evaluate(str(tmp_path / "sure.policy"), "episodes=8", "eval_seed=3",
                               "deterministic=false")
    assert code == 0, err
    sure = _report(out)[1]["runs"][0]["returns"]
    np.testing.assert_allclose(sure, seeded, rtol=1e-3)
    assert not np.allclose(sampled, seeded, rtol=1e-3)
    # An exported file evaluates as its run does, with keys from eval_seed (default 0).
    policy.export(run.run_dir, str(tmp_path / "point.policy"), seed=0)
    code, out, err = _evaluate(str(tmp_path / "point.policy"), "episodes=8", "eval_seed=3")
    assert code == 0, err
    path, report = _report(out)
    name = "point_step300_tests.user_envs-make_falling_point_8ep_evalseed3.json"
    assert path == str(tmp_path / "eval" / name)
    assert report["runs"][0]["returns"] == seeded and report["policy_file"] == str(tmp_path / "point.policy")
    assert report["episode_length"] == 40  # the run's time limit, recorded in the file


def test_another_env_with_the_same_sizes_and_one_without(run, tmp_path):
    out_file = tmp_path / "fast.json"
    code, out, err = _evaluate(run.run_dir, "env=fast", "episodes=3", f"out={out_file}")
    assert code == 0, err
    report = json.loads(out_file.read_text())
    assert (report["env"], report["trained_on"]) == ("fast", ENV)
    assert report["episode_length"] == 1000  # fast's own time limit, not the run's 40
    assert all(r["lengths"] == [1000] * 3 for r in report["runs"])  # fast never terminates
    code, out, err = _evaluate(run.run_dir, "env=inverted_pendulum")
    assert code == 2 and out == ""
    assert err == ("error: env=inverted_pendulum has 4 observations and 1 actions, the policy "
                   f"(trained on {ENV}) 2 and 1: the sizes differ\n")


def test_every_bad_input_is_one_line_and_exit_2(run, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(run.run_dir, damaged)
    shard = next(p for p in sorted((damaged / "checkpoints" / "300").rglob("*"))
                 if p.is_file() and p.stat().st_size > 100 and p.name != "catsac_files.json")
    shard.write_bytes(shard.read_bytes()[:50])
    (tmp_path / "not_a_run").mkdir()
    cases = {
        (str(tmp_path / "nowhere"),): f"{tmp_path / 'nowhere'} does not exist",
        (str(tmp_path / "not_a_run"),): "has no config.yaml: not a catsac_jax run directory",
        (run.run_dir, "seed=5"): "seed=5 is not in this run (seeds 0..2)",
        (run.run_dir, "beta=0.5"): "beta is not swept in this run",
        (run.run_dir, "step=150"): "step=150 has no checkpoint in",
        (run.run_dir, "episodes=0"): "episodes=0 must be >= 1",
        (run.run_dir, "episodes=many"): "episodes=many is not an integer",
        (run.run_dir, "deterministic=maybe"): "deterministic=maybe is not true or false",
        (run.run_dir, "colour=red"): "unknown option 'colour'",
        (run.run_dir, "env=no_such_env"): "env=no_such_env is not a Brax environment",
        (run.run_dir, f"out={tmp_path}"): "is a directory: name the file to write",
        (str(damaged),): "the checkpoint at step 300 of",
    }
    for args, message in cases.items():
        code, out, err = _evaluate(*args)
        assert code == 2, (args, err)
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, (args, err)
    code, _, err = _evaluate(str(damaged), "step=200")  # the older checkpoints are intact
    assert code == 0, err
    with pytest.raises(rundir.RunDirError, match="is damaged"):
        policy.load(str(damaged))


def test_the_command_as_a_user_types_it(run, tmp_path):
    """The real command line from another directory, with a relative run directory; the file
    it says it wrote is there."""
    def command(*args):  # the file it says it wrote, which must be there
        proc = subprocess.run([sys.executable, "-m", "catsac_jax.evaluate", *args], capture_output=True,
                              text=True, cwd=tmp_path, env=cli_env(), timeout=300)
        assert proc.returncode == 0, proc.stderr
        wrote = proc.stdout.strip().splitlines()[-1].removeprefix("wrote ")
        assert (tmp_path / wrote).is_file()
        return wrote

    shutil.copytree(run.run_dir, tmp_path / "runs" / "mine")
    assert command("runs/mine/", "episodes=5") == f"runs/mine/eval/step300_{ENV.replace(':', '-')}_5ep.json"
    # an exported file named as it is typed in its own folder: the output beside it
    policy.export(str(tmp_path / "runs" / "mine"), str(tmp_path / "mine.policy"), seed=2)
    assert command("mine.policy", "episodes=3") == f"./eval/mine_step300_{ENV.replace(':', '-')}_3ep.json"


def test_sim_to_sim_evaluates_each_policy_on_both_simulators_once(run, tmp_path, monkeypatch):
    """experiments/studies/sim_to_sim.py on the run's two policies as a one-task "suite" whose
    counterpart is `fast` (2 observations, 1 action as well), then on one whose sizes differ."""
    from experiments.studies import sim_to_sim

    program = tmp_path / "gym" / "fp-catsac-seeds0-1"
    program.mkdir(parents=True)
    code, _, err = main_in_process(policy.main, [run.run_dir, f"out={program}"])
    assert code == 0, err
    monkeypatch.setattr(sim_to_sim, "TASKS", {"fast": ENV})
    found = sim_to_sim.policy_files([str(tmp_path / "brax"), str(tmp_path / "gym")])
    assert [(p["env"], p["algo"], p["seed"]) for p in found] == [(ENV, "catsac", s) for s in (0, 1, 2)]
    kept = str(tmp_path / "evaluations.json")
    evaluations = sim_to_sim.evaluate_new(found, {}, kept, episodes=6)
    assert sorted(evaluations) == sorted(f"{p['path']} on {env}" for p in found for env in (ENV, "fast"))
    files = [str(program / f"seed{s}.policy") for s in (0, 1, 2)]
    direct = evaluate.evaluate(evaluate.from_files(files), {"episodes": 6, "eval_seed": 0, "env": "fast"})
    there = [r["return"] for r in direct["runs"]]
    assert [evaluations[f"{p['path']} on fast"]["return"] for p in found] == there
    monkeypatch.setattr(evaluate, "evaluate", lambda *a: pytest.fail("evaluated again"))
    assert sim_to_sim.evaluate_new(found, sim_to_sim._load(kept), kept, episodes=6) == evaluations
    row = sim_to_sim.table(found, evaluations)[2]
    assert row.startswith(f"| {ENV} | fast | catsac | 3 |")
    own = [evaluations[f"{p['path']} on {ENV}"]["return"]["mean"] for p in found]
    there = [r["mean"] for r in there]
    assert row.startswith(f"| {ENV} | fast | catsac | 3 | {np.mean(own):.1f} ± {np.std(own):.1f} | "
                          f"{np.mean(there):.1f} ± {np.std(there):.1f} | "
                          f"{np.mean(there) / np.mean(own):.0%} |")
    out = tmp_path / "report"
    first = open(sim_to_sim.write_report(found, evaluations, str(out))).read()
    again = open(sim_to_sim.write_report(found, evaluations, str(out))).read()
    assert again == first  # a function of the kept evaluations
    assert "Cells without published policies yet" in first and "fast sac, fast catsac" in first
    monkeypatch.undo()
    monkeypatch.setattr(sim_to_sim, "TASKS", {"inverted_pendulum": ENV})
    refused = sim_to_sim.evaluate_new(found, {}, str(tmp_path / "other.json"), episodes=6)
    row = sim_to_sim.table(found, refused)[2]
    assert "not comparable: env=inverted_pendulum has 4 observations and 1 actions" in row
