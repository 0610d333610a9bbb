"""The Swiss Roll experiment: maze geometry, metrics against hand computations, the jitted run,
and the script end to end on a tiny maze."""

import csv
import json
import math
import os
import subprocess
import sys

import chex
import numpy as np
import pytest

from catsac_jax.tools import swiss_roll as sr
from tests.helpers import REPO, cli_env

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

SCRIPT = os.path.join(REPO, "experiments", "studies", "swiss_roll.py")


@pytest.mark.parametrize("size", [5, 7, 15])
def test_spiral_is_one_corridor_from_corner_to_centre(size):
    path = sr.spiral_path(size)
    assert tuple(path[0]) == (0, 0)
    assert tuple(path[-1]) in {(size // 2, size // 2), (size // 2, size // 2 - 1),
                               (size // 2 + 1, size // 2 - 1)}
    assert len({tuple(c) for c in path}) == len(path)  # no cell twice
    steps = np.abs(np.diff(path, axis=0)).sum(axis=1)
    np.testing.assert_array_equal(steps, 1)  # each move to a neighbour
    # Walls between the turns: two corridor cells touch only if they are consecutive on the path,
    # so the walk is the only way from start to goal.
    touching = np.abs(path[:, None] - path[None]).sum(-1) == 1
    index = np.arange(len(path))
    np.testing.assert_array_equal(touching, np.abs(index[:, None] - index[None]) == 1)


def test_spiral_lengths():
    assert [len(sr.spiral_path(n)) for n in (5, 7, 15)] == [17, 31, 127]


def test_positions_scale_the_grid_to_the_unit_square():
    path = sr.spiral_path(7)
    pos = sr.positions(path, 7)
    chex.assert_shape(pos, (len(path), 2))
    assert pos.dtype == np.float32
    np.testing.assert_allclose(pos[0], [-1.0, 1.0])  # top-left corner
    np.testing.assert_allclose(pos[6], [1.0, 1.0])  # the end of the first row
    np.testing.assert_allclose(pos[12], [1.0, -1.0])  # bottom-right corner


def test_roc_auc_against_hand_counts():
    # positives 0.4, 0.8 above both negatives 0.1, 0.35: every pair ordered
    assert float(sr.roc_auc(np.array([0.1, 0.4, 0.35, 0.8]),
                            np.array([False, True, False, True]))) == 1.0
    # positives {1, 2}, negatives {1, 0}: pairs 1>1 tie (0.5), 1>0, 2>1, 2>0 -> 3.5 / 4
    assert float(sr.roc_auc(np.array([1.0, 1.0, 0.0, 2.0]),
                            np.array([True, False, False, True]))) == 0.875
    # reversed order: 0
    assert float(sr.roc_auc(np.array([0.0, 1.0]), np.array([True, False]))) == 0.0
    assert math.isnan(float(sr.roc_auc(np.ones(3), np.ones(3, bool))))


def test_metrics_of_the_ideal_and_a_hand_picture():
    cells, margin = 14, 0.2
    n = np.arange(1, cells + 1)[:, None]
    i = np.arange(cells)[None, :]
    ideal = np.where(i < n, 0.0, 5 * margin)[None].astype(np.float32)  # [1 seed, n, i]
    m = sr.metrics(ideal, margin)
    chex.assert_shape(list(m.values()), (1, cells))
    np.testing.assert_allclose(m["auc"][0, :-1], 1.0)
    assert np.isnan(m["auc"][0, -1])  # everything visited: no unvisited class
    far_defined = np.arange(1, cells + 1) <= cells - sr.FAR_AHEAD
    np.testing.assert_allclose(m["far_unvisited_fraction"][0, far_defined], 1.0)  # clipped to m
    assert np.isnan(m["far_unvisited_fraction"][0, ~far_defined]).all()
    np.testing.assert_allclose(m["visited_clipped"][0], 0.0)

    # n = 1 by hand: the visited cell 0 at 0.3 (clipped to 0.2); the far cells 10..13 at
    # 0.05, 0.05, 0.1, 0.1; every unvisited cell below the visited one.
    picture = np.full((1, cells, cells), 0.05, np.float32)
    picture[0, 0, 0] = 0.3
    picture[0, 0, 12:] = 0.1
    m = sr.metrics(picture, margin)
    np.testing.assert_allclose(m["visited_clipped"][0, 0], 0.2)
    np.testing.assert_allclose(m["far_unvisited_fraction"][0, 0], (0.05 * 2 + 0.1 * 2) / 4 / margin,
                               rtol=1e-6)
    assert m["auc"][0, 0] == 0.0  # the visited cell is the most curious


TINY = sr.SwissRollConfig(size=7, seeds=3, steps_per_cell=20)


@pytest.fixture(scope="module")
def tiny_runs():
    return {method: np.asarray(sr.run(TINY, method)) for method in sr.METHODS}


def test_run_shapes_and_determinism(tiny_runs):
    cells = len(sr.spiral_path(TINY.size))
    for method, curiosity in tiny_runs.items():
        chex.assert_shape(curiosity, (TINY.seeds, cells, cells))
        assert curiosity.dtype == np.float32
        assert np.isfinite(curiosity).all() and (curiosity >= 0).all()
        assert not np.allclose(curiosity[0], curiosity[1])  # seeds differ
        np.testing.assert_array_equal(curiosity, np.asarray(sr.run(TINY, method)))


def test_xrnd_without_its_hinge_is_rnd(tiny_runs):
    """beta = 0 leaves X-RND's loss equal to RND's: same networks, same minibatches."""
    no_hinge = np.asarray(sr.run(TINY.replace(beta=0.0), "xrnd"))
    np.testing.assert_allclose(no_hinge, tiny_runs["rnd"], rtol=1e-4, atol=1e-6)
    assert not np.allclose(tiny_runs["xrnd"], tiny_runs["rnd"], rtol=1e-2)


def test_training_lowers_curiosity_of_visited_cells(tiny_runs):
    for curiosity in tiny_runs.values():
        # after all cells are visited and trained on, every cell is less curious than at the start
        assert np.mean(curiosity[:, -1]) < 0.2 * np.mean(curiosity[:, 0])


def test_xrnd_keeps_far_unvisited_cells_more_curious():
    """The paper's claim, on an 11x11 maze: a regression guard for the hinge's sign and margin."""
    cfg = sr.SwissRollConfig(size=11, seeds=4)
    far = {method: np.nanmean(sr.metrics(sr.run(cfg, method), cfg.margin)["far_unvisited_fraction"])
           for method in sr.METHODS}
    assert far["xrnd"] > far["rnd"] + 0.1, far


def test_config_rejects_bad_values():
    for bad in ({"size": 6}, {"size": 3}, {"seeds": 0}, {"margin": 0.0}, {"lr": -1.0}):
        with pytest.raises(ValueError):
            sr.SwissRollConfig(**bad)
    with pytest.raises(ValueError, match="method"):
        sr.run(TINY, "icm")


def script(*args, cwd):
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, cwd=cwd,
                          env=cli_env(), timeout=600)


def test_script_on_a_tiny_maze(tmp_path):
    out = tmp_path / "sr"
    done = script("--size", "7", "--seeds", "2", "--steps-per-cell", "10", "--no-robustness",
                  "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    names = {"fig2a_maze.png", "fig2b_rnd.png", "fig2c_xrnd.png", "fig7_rnd_maps.png",
             "fig8_xrnd_maps.png", "metrics.png", "metrics.csv", "maps.csv", "figures.json",
             "summary.md"}
    assert {p.name for p in out.iterdir()} == names
    for name in names:
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "sr.incomplete").exists()

    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    cells = len(sr.spiral_path(7))
    assert [(r["method"], int(r["n"])) for r in rows] == \
        [(m, n) for m in sr.METHODS for n in range(1, cells + 1)]
    for row in rows:
        n = int(row["n"])
        auc, far, visited = (row[f"{k}_mean"] for k in sr.METRICS)
        assert (auc == "") == (n == cells)
        assert (far == "") == (n > cells - sr.FAR_AHEAD)
        assert 0.0 <= float(visited) <= TINY.margin
        if auc:
            assert 0.0 <= float(auc) <= 1.0
        if far:
            assert 0.0 <= float(far) <= 1.0

    summary = (out / "summary.md").read_text()
    assert "## Verdict" in summary and "**X-RND" in summary
    assert "--size 7 --seeds 2" in summary  # the exact command

    # maps.csv: the seeds' mean of min(c, m), per visit count and cell, within [0, m]
    with open(out / "maps.csv", newline="") as f:
        maps = list(csv.DictReader(f))
    assert [(r["method"], int(r["n"])) for r in maps] == [(r["method"], int(r["n"])) for r in rows]
    assert all(0.0 <= float(v) <= TINY.margin for r in maps for k, v in r.items() if k.startswith("cell_"))
    assert json.loads((out / "figures.json").read_text()) == {"size": 7, "margin": TINY.margin, "seeds": 2}

    # The figures again from the files alone: the same images, nothing else touched.
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for name in [n for n in before if n.endswith(".png")]:
        (out / name).unlink()
    redrawn = script("--plot-only", "--out", str(out), cwd=tmp_path)
    assert redrawn.returncode == 0, redrawn.stderr
    assert redrawn.stdout.startswith(f"redrew 6 figures in {out}: fig2a_maze.png, ")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    refused = script("--plot-only", "--out", str(tmp_path), cwd=tmp_path)
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"error: {tmp_path} has no metrics.csv, maps.csv, figures.json: not a Swiss Roll result "
        "with its figures' data (run without --plot-only to make one)"]

    # A rerun replaces the previous result whole.
    (out / "stale.txt").write_text("old")
    again = script("--size", "7", "--seeds", "2", "--steps-per-cell", "10", "--no-robustness",
                   "--out", str(out), cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert not (out / "stale.txt").exists()


def test_script_rejects_bad_input_without_touching_files(tmp_path):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    plots = tmp_path / "plots"  # another tool's summary.md: not ours to replace
    plots.mkdir()
    (plots / "summary.md").write_text("# Final returns\n")
    for args in (["--size", "6"], ["--seeds", "0"], ["--out", str(other)], ["--out", str(plots)]):
        done = script(*args, cwd=tmp_path)
        assert done.returncode == 2, (args, done.stderr)
        assert "Traceback" not in done.stderr
        assert "error:" in done.stderr.strip().splitlines()[-1]
    assert (other / "notes.txt").read_text() == "keep"
    assert (plots / "summary.md").read_text() == "# Final returns\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "plots"]
