"""Reproducing a published cell as a researcher does from a clone: every campaign's plan with no
run directories (what the committed results hold, their recorded wall times, a from-scratch
estimate) and on an empty results directory (estimates from the committed results, per env),
`--only` choosing a cell, and the by-hand command `--commands` prints, run for a few steps at
its pinned commit."""

import importlib
import os
import re
import subprocess
import sys

import pytest

from experiments.campaigns import campaign, gym_campaign
from tests.helpers import REPO, cli_env

CAMPAIGNS = ["mujoco_campaign", "ablations_campaign", "gym_campaign", "sim_to_sim_campaign",
             "mechanism_campaign"]


def _plan(name, capsys, *args) -> list[str]:
    assert importlib.import_module(f"experiments.campaigns.{name}").main(["--plan", *args]) == 0
    return capsys.readouterr().out.splitlines()


def _duration(line: str) -> int:
    """Seconds of the last 'about H:MM:SS' in a plan line."""
    hours, minutes, seconds = re.findall(r"about (?:(\d+) days?, )?(\d+):(\d\d):(\d\d)", line)[-1][1:]
    return int(hours) * 3600 + int(minutes) * 60 + int(seconds)


@pytest.mark.parametrize("name", CAMPAIGNS)
def test_each_plan_on_a_clone_says_what_the_results_record_and_a_rerun_would_take(name, tmp_path,
                                                                                   capsys):
    module = importlib.import_module(f"experiments.campaigns.{name}")
    lines = _plan(name, capsys, "--runs", str(tmp_path / "no-runs"))
    tasks = [line for line in lines if line.startswith(("done   ", "left   "))]
    assert len(tasks) == len(module.TASKS)
    done = [line for line in tasks if line.startswith("done   ")]
    for line in done:
        assert "; from scratch here about " in line, line
        # a published run records its wall time and the CPU kind it ran on
        assert re.search(r"recorded \d+:\d\d:\d\d( on .+| \(CPU kind not recorded\));", line), line
    scratch = next(line for line in lines if line.startswith("from scratch, all "))
    assert f"all {len(module.TASKS)} task(s) here (" in scratch and _duration(scratch) > 0
    if done:
        assert "the done ones' results record " in scratch

    empty = _plan(name, capsys, "--runs", str(tmp_path / "no-runs"), "--results", str(tmp_path / "empty"))
    left = [line for line in empty if line.startswith(("done   ", "left   "))]
    assert len(left) == len(module.TASKS) and all(line.startswith("left   ") for line in left)


@pytest.mark.parametrize("target, script", [
    ("mujoco-plan", "mujoco_campaign"), ("ablations-plan", "ablations_campaign"),
    ("gym-plan", "gym_campaign"), ("sim-to-sim-plan", "sim_to_sim_campaign"),
    ("mechanism-plan", "mechanism_campaign")])
def test_make_plan_passes_its_arguments(target, script):
    shown = subprocess.run(["make", "-n", "--no-print-directory", target,
                            "ARGS=--only Walker2d-v5 --results /tmp/x"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.splitlines()[-1].endswith(
        f"experiments/campaigns/{script}.py --plan --only Walker2d-v5 --results /tmp/x"), shown.stdout


def test_an_empty_results_directory_estimates_each_env_from_its_own_committed_runs(tmp_path, capsys):
    """Not the Brax campaign's rate for every Gymnasium env: Walker2d's from Walker2d's runs."""
    lines = _plan("gym_campaign", capsys, "--runs", str(tmp_path / "d"), "--results", str(tmp_path / "r"))
    by_run = {line.split()[1]: _duration(line) for line in lines if line.startswith("left   ")}
    walker, ant = by_run["Walker2d-v5-sac-seeds0-1"], by_run["Ant-v5-catsac-seeds0-1"]
    assert walker != ant
    # the same figure as the committed results give for a rerun of that task
    clone = _plan("gym_campaign", capsys, "--runs", str(tmp_path / "d"))
    walker_done = next(line for line in clone if line.split()[1:2] == ["Walker2d-v5-sac-seeds0-1"])
    assert _duration(walker_done) == walker


def test_only_selects_one_cell_and_a_typo_is_one_line(tmp_path, capsys):
    lines = _plan("gym_campaign", capsys, "--runs", str(tmp_path), "--only", "Walker2d-v5")
    names = [line.split()[1] for line in lines if line.startswith(("done   ", "left   "))]
    assert names == [t.run.name for t in gym_campaign.TASKS if "Walker2d-v5" in t.run.name]
    assert len(names) == 4 and "from scratch, all 4 task(s)" in "\n".join(lines)
    with pytest.raises(SystemExit) as stop:
        gym_campaign.main(["--plan", "--only", "Walkr2d"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --only Walkr2d matches no program; the programs: Ant-v5-")


@pytest.mark.slow  # trains the cell's first program for a few steps at its pinned commit
def test_the_by_hand_command_of_a_cell_runs_at_its_pinned_commit(tmp_path, capsys):
    assert gym_campaign.main(["--commands", "--only", "Walker2d-v5-sac-seeds0-1"]) == 0
    header, block = capsys.readouterr().out.strip().split("\n\n")
    assert header.startswith("# from the repository root, with its environment active")
    block = block.splitlines()
    run = next(t.run for t in gym_campaign.TASKS if t.run.name == "Walker2d-v5-sac-seeds0-1")
    full = subprocess.run(["git", "rev-parse", f"{run.code}^{{commit}}"], cwd=REPO,
                          capture_output=True, text=True, check=True).stdout.strip()
    assert block[0] == f"# Walker2d-v5-sac-seeds0-1: catsac_jax/ of the pinned commit {full}"
    assert block[1] == f"git worktree add ../catsac_jax-{full[:10]} {full} && cd ../catsac_jax-{full[:10]}"
    command = block[2]
    assert command.startswith("python -m catsac_jax.train env=gym/Walker2d-v5 algo=sac seeds=2 ")
    assert command.endswith("total_steps=200000 run_dir=runs/Walker2d-v5-sac-seeds0-1")
    # the same code as the worktree holds (its catsac_jax/, extracted as the campaign does),
    # the same keys, a few steps on small networks
    _, tree = campaign.code_tree(full, str(tmp_path / "runs"))
    keys = dict(arg.split("=", 1) for arg in command.split()[3:])
    keys.update(total_steps="200", learning_starts="100", episode_length="50", eval_every="100",
                eval_episodes="1", buffer_size="1000", hidden_size="16", batch_size="32",
                run_dir=str(tmp_path / "cell"))
    proc = subprocess.run([sys.executable, "-m", "catsac_jax.train", *(f"{k}={v}" for k, v in keys.items())],
                          cwd=tree, env=cli_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert os.path.exists(tmp_path / "cell" / "summary.json")


def test_the_docs_by_hand_commands_are_what_the_campaigns_print(capsys):
    """docs/experiments.md's Walker2d commands, line for line, from --commands."""
    from experiments.campaigns import mujoco_campaign

    doc = open(os.path.join(REPO, "docs", "experiments.md")).read()
    for module, name in ((mujoco_campaign, "walker2d-sac-seeds0-1"),
                         (gym_campaign, "Walker2d-v5-catsac-seeds0-1")):
        assert module.main(["--commands", "--only", name]) == 0
        block = capsys.readouterr().out.strip().split("\n\n")[1].splitlines()
        assert block[1] in doc and block[2] in doc, block
