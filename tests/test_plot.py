"""`python -m catsac_jax.plot`: curves, diagnostics and the final-return table from run
directories, finished or still being written."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from catsac_jax import plot, rundir
from tests.helpers import REPO, cli_env

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


def plot_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "catsac_jax.plot", *args], capture_output=True,
                          text=True, cwd=cwd, env=cli_env(), timeout=300)


@pytest.fixture(scope="module")
def plotted(sweep_runs, tmp_path_factory):
    swept, alone = sweep_runs
    out = tmp_path_factory.mktemp("plots")
    proc = plot_cli(swept.run_dir, alone[0.1].run_dir, "--out", str(out), cwd=REPO)
    return proc, out, swept, alone


def test_cli_writes_curves_diagnostics_and_table(plotted):
    proc, out, _, _ = plotted
    assert proc.returncode == 0, proc.stderr
    assert sorted(os.listdir(out)) == ["diagnostics.png", "diagnostics.svg", "learning_curves.png",
                                       "learning_curves.svg", "summary.md"]
    for name in ("diagnostics.png", "learning_curves.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / name).stat().st_size > 10_000  # axes, lines and text, not an empty canvas
    assert (out / "learning_curves.svg").read_text().lstrip().startswith("<?xml")
    assert "| curve |" in proc.stdout


def test_one_curve_per_grid_point_and_run_labelled_by_what_differs(plotted):
    _, _, swept, alone = plotted
    curves = plot.load([swept.run_dir, alone[0.1].run_dir])
    labels = [c.label for c in curves]
    # The grid's points differ in beta; the lone beta=0.1 run matches the first point in every
    # key, so it is told apart by its directory.
    assert labels == ["fast/catsac beta=0.1 (grid)", "fast/catsac beta=0.5",
                      "fast/catsac beta=0.1 (beta0.1)"]
    assert [c.seeds for c in curves] == [[0, 1]] * 3


def test_table_values_are_the_rows_mean_and_std(plotted):
    _, out, swept, _ = plotted
    table = (out / "summary.md").read_text().splitlines()
    final = [r["eval_return"] for r in swept.rows if r["beta"] == 0.5 and r["step"] == 300]
    row = next(line for line in table if "beta=0.5" in line)
    assert f"| 300 | 2 | {np.mean(final):.2f} ± {np.std(final):.2f} |" in row
    assert row.endswith("| finished |")


def test_series_keeps_only_steps_every_seed_reached(sweep_runs):
    swept, _ = sweep_runs
    curve = plot.load([swept.run_dir])[0]
    curve.rows = [r for r in curve.rows if not (r["seed"] == 1 and r["step"] == 300)]
    steps, values = curve.series("eval_return")
    assert steps.tolist() == [100, 200] and values.shape == (2, 2)
    assert curve.columns("alpha_level_") == ["alpha_level_-1", "alpha_level_0", "alpha_level_1"]


def test_a_run_in_progress_plots_up_to_its_last_complete_row(sweep_runs, tmp_path):
    _, alone = sweep_runs
    run = tmp_path / "running"
    shutil.copytree(alone[0.5].run_dir, run)
    os.remove(run / rundir.SUMMARY_FILE)
    text = (run / rundir.METRICS_FILE).read_text()
    lines = text.splitlines(keepends=True)
    (run / rundir.METRICS_FILE).write_text("".join(lines[:-1]) + lines[-1][:25])  # mid-write
    rows = rundir.read_metrics(str(run))
    assert [(r["step"], r["seed"]) for r in rows][-2:] == [(200, 1), (300, 0)]
    proc = plot_cli(str(run), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "| 200 | 2 |" in proc.stdout and "in progress" in proc.stdout  # step 300 lacks seed 1
    assert (run / "plots" / "learning_curves.png").exists()


def test_bad_run_dirs_are_one_line_errors(tmp_path, sweep_runs):
    empty = tmp_path / "empty"
    empty.mkdir()
    compiling = tmp_path / "compiling"
    compiling.mkdir()
    (compiling / rundir.CONFIG_FILE).write_text("env: fast\nalgo: sac\n")
    for target, message in ((empty, "has no config.yaml"), (compiling, "has no evaluations yet")):
        proc = plot_cli(str(target), cwd=tmp_path)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {target} {message}"), proc.stderr
    assert sorted(os.listdir(tmp_path)) == ["compiling", "empty"]  # nothing written


def _one_seed_curve(levels=1):
    rows = [{"step": s, "seed": 0, "eval_return": float(s), "entropy": -1.0,
             "target_entropy": -1.0, **{f"level_{k}": 1.0 / (2 * levels + 1)
                                        for k in range(-levels, levels + 1)},
             **{f"alpha_level_{k}": 1.0 for k in range(-levels, levels + 1)}}
            for s in (100, 200)]
    return plot.Curve("runs/x", {}, {}, rows, "finished", label="fast/catsac", seeds=[0])


def test_a_one_seed_plot_says_one_seed_and_no_std():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plot.learning_curves([_one_seed_curve()], plt)
    ax = fig.axes[0]
    assert ax.get_title() == "learning curves"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["fast/catsac (1 seed)"]
    plt.close(fig)


def test_the_familiar_level_k0_is_drawn_dark_not_pale_grey():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    fig = plot.diagnostics([_one_seed_curve(levels=2)], plt)
    lines = {line.get_label(): to_rgb(line.get_color()) for line in fig.axes[0].get_lines()}
    assert list(lines) == ["k=-2", "k=-1", "k=0", "k=1", "k=2"]
    assert lines["k=0"] == (0.0, 0.0, 0.0)
    assert all(max(c) > 0.5 for k, c in lines.items() if k != "k=0")  # the map's colours
    plt.close(fig)
