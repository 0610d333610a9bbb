"""experiments/studies/curves.py (the README's example curves) on a tiny preset of the `fast` env:
trains each algorithm once, keeps its CSVs and draws from the copies, does not train a finished
run again, and refuses a work directory made with other keys in one line."""

import os

import pytest

from catsac_jax import train as trainer
from experiments.studies import curves
from tests.helpers import TINY

pytestmark = pytest.mark.slow  # trains (make test-fast skips)

TINY_KEYS = dict(TINY, hidden_size=16, curiosity_hidden_size=16, curiosity_layers=2,
                 curiosity_features=8, batch_size=32, seeds=1, total_steps=200)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The tiny preset trained and drawn once through the command line's main()."""
    root = tmp_path_factory.mktemp("curves")
    work, out = str(root / "work"), str(root / "out")
    curves.PRESETS["tiny"] = curves.Preset("tiny", TINY_KEYS)
    try:
        assert curves.main(["--preset", "tiny", "--work", work, "--out", out]) == 0
    finally:
        del curves.PRESETS["tiny"]
    return work, out


def test_kept_runs_and_figures(made):
    work, out = made
    for algo in curves.ALGOS:
        assert sorted(os.listdir(os.path.join(out, "runs", algo))) == sorted(curves.KEPT)
        assert os.path.isdir(os.path.join(work, algo, "checkpoints"))  # the work dir keeps them
    assert {"learning_curves.png", "diagnostics.png", "summary.md"} <= set(os.listdir(out))
    table = open(os.path.join(out, "summary.md")).read()
    assert "fast/catsac" in table and "fast/sac" in table and "finished" in table


def test_finished_runs_are_not_trained_again(made, monkeypatch, capsys):
    work, out = made

    def refuse(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(trainer, "run", refuse)
    curves.train(curves.Preset("tiny", TINY_KEYS), work, out)
    assert capsys.readouterr().out.count("finished, not trained again") == len(curves.ALGOS)


@pytest.mark.parametrize("keys, message", [
    (dict(seeds=2), "is a finished run with seeds=1, not seeds=2: give another --work"),
    (dict(total_steps=100), "is a finished run of 200 steps, not total_steps=100"),
])
def test_work_dir_of_other_keys_is_refused(made, capsys, keys, message):
    work, out = made
    curves.PRESETS["other"] = curves.Preset("tiny", dict(TINY_KEYS, **keys))
    try:
        code = curves.main(["--preset", "other", "--work", work, "--out", out])
    finally:
        del curves.PRESETS["other"]
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and message in err and "\n" not in err
