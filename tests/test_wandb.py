"""Weights & Biases logging (`wandb_project=`): the scalars TensorBoard gets plus the config,
one W&B run per run directory that a resume continues; W&B's own offline mode end to end."""

import csv
import dataclasses
import glob
import os
import sys
import types

import pytest

from catsac_jax import train
from catsac_jax.config import Config, ConfigError
from catsac_jax.host import metrics_log
from tests.helpers import TINY, tiny_config

pytestmark = pytest.mark.slow  # trains


def _config(run_dir, **overrides):
    return tiny_config(**{**TINY, "algo": "sac", "total_steps": 200, "checkpoint_every": 100,
                          "wandb_project": "catsac-tests", "run_dir": str(run_dir), **overrides})


def _run_and_resume(run_dir):
    train.run(_config(run_dir), progress=False)
    return train.run(dataclasses.replace(_config(run_dir, total_steps=300), run_dir=None,
                                         resume=str(run_dir)), given={"resume", "total_steps"},
                     progress=False)


def test_the_scalars_and_config_reach_one_wandb_run_that_a_resume_continues(tmp_path, monkeypatch):
    calls = []

    class Run:
        def log(self, values, step):
            calls.append(("log", step, values))

        def finish(self, exit_code):
            calls.append(("finish", exit_code))

    def init(**kwargs):
        calls.append(("init", kwargs))
        return Run()

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=init))
    result = _run_and_resume(tmp_path / "run")
    inits = [c[1] for c in calls if c[0] == "init"]
    assert len(inits) == 2 and inits[0]["id"] == inits[1]["id"]
    assert open(tmp_path / "run" / metrics_log.WANDB_ID_FILE).read().strip() == inits[0]["id"]
    assert {k: inits[0][k] for k in ("project", "resume", "name")} == {
        "project": "catsac-tests", "resume": "allow", "name": "run"}
    assert inits[0]["config"]["algo"] == "sac" and inits[0]["config"]["hidden_size"] == 16
    logs = [c for c in calls if c[0] == "log"]
    assert [step for _, step, _ in logs] == [100, 200, 300]
    assert [c for c in calls if c[0] == "finish"] == [("finish", 0), ("finish", 0)]
    with open(os.path.join(result.run_dir, "metrics.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    for (_, step, values), row in zip(logs, rows, strict=True):
        assert int(row["step"]) == step
        expected = {f"{k}/seed0": float(v) for k, v in row.items()
                    if k not in ("step", "seed") and v not in ("", "nan")}
        assert values.keys() == expected.keys() and "eval_return/seed0" in values
        assert all(values[k] == pytest.approx(expected[k], rel=1e-6) for k in values)


def test_offline_wandb_writes_one_run_for_the_run_and_its_resume(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    _run_and_resume(tmp_path / "run")
    run_id = open(tmp_path / "run" / metrics_log.WANDB_ID_FILE).read().strip()
    segments = sorted(glob.glob(os.path.join(tmp_path, "run", "wandb", "offline-run-*")))
    assert len(segments) == 2 and all(s.endswith(f"-{run_id}") for s in segments)
    for segment in segments:  # W&B's record log: our scalar names are in it
        with open(os.path.join(segment, f"run-{run_id}.wandb"), "rb") as fh:
            assert b"eval_return/seed0" in fh.read()


def test_wandb_asked_for_but_not_installed_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # what `import wandb` sees without it
    metrics_log.check_wandb(Config())  # not asked for: nothing to check
    with pytest.raises(ConfigError, match=r"wandb_project=p needs wandb: pip install "
                                          r"'catsac_jax\[wandb\]'"):
        metrics_log.check_wandb(Config(wandb_project="p"))


def test_a_wandb_that_cannot_start_stops_in_one_line_whose_command_goes_on(tmp_path, monkeypatch,
                                                                             capsys):
    """W&B refusing to start (not logged in, no network) stops a new run and a resume before
    they train, in one line; the command it names, as printed (a relative run_dir), continues
    once W&B starts, and a resume's own total_steps is kept."""
    import shlex

    from tests.helpers import metrics, tiny_args

    class Run:
        def log(self, values, step):
            pass

        def finish(self, exit_code):
            pass

    refusals = []

    def init(**kwargs):
        if refusals:
            raise RuntimeError(refusals.pop())
        return Run()

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=init))
    monkeypatch.chdir(tmp_path)
    for args in (tiny_args(algo="sac", total_steps=200, wandb_project="p", run_dir="runs/w"),
                 ["resume=runs/w", "total_steps=300"]):
        refusals.append("api_key not configured (no-tty)")
        assert train.main(args) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(
            "error: Weights & Biases could not start (RuntimeError: api_key not configured "
            "(no-tty)); the run directory is intact: fix that (or set WANDB_MODE=offline), then "), err
        command = err[0].rsplit("), then ", 1)[1]
        assert command == "python -m catsac_jax.train resume=runs/w"
        assert train.main(shlex.split(command)[3:]) == 0
    assert [r["step"] for r in metrics(tmp_path / "runs" / "w")] == ["100", "200", "300"]
