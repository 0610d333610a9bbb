"""The plain progress lines (no terminal): the ETA follows the recent rate, a sweep's return
is given per grid point, and a phase with nothing else to show says what it does and how long
it took."""

import numpy as np

from catsac_jax.config import Config
from catsac_jax.host import metrics_log


def test_plain_eta_uses_the_recent_rate_not_the_whole_run(capsys):
    now = [0.0]
    bar = metrics_log.Progress(total=20_000, initial=0, enabled=True, clock=lambda: now[0])
    for chunk in range(1, 11):  # 5 random-phase chunks of 0.1 s, then 5 learning ones of 10 s
        now[0] += 0.1 if chunk <= 5 else 10.0
        bar.update(chunk * 1000, 1000, 100.0, "1.00")
    last = capsys.readouterr().out.strip().splitlines()[-1]
    # 10K steps left at the last 5 chunks' 10 s per 1000 (the whole run's average: 50 s)
    assert last.startswith("step 10000/20000") and last.endswith("ETA 0:01:40")
    assert bar.eta_seconds() == 100.0


def test_eta_before_a_full_window_uses_every_chunk_since_the_start():
    now = [100.0]
    bar = metrics_log.Progress(total=5000, initial=2000, enabled=False, clock=lambda: now[0])
    now[0] += 4.0
    bar.update(3000, 1000, 250.0, "0.00")  # a resume at 2000: 1000 steps in 4 s, 2000 left
    assert bar.eta_seconds() == 8.0


def _rows(cfg, returns):
    """Rows of one evaluation at step 1000 with the given eval_return per run (run-axis order)."""
    from catsac_jax.config import members

    return [{"step": 1000, "seed": seed, **point, "eval_return": r}
            for (point, seed), r in zip(members(cfg), returns, strict=True)]


def test_a_sweep_s_progress_gives_each_grid_point_its_own_mean():
    plain = Config(seeds=2)
    assert metrics_log.eval_text(plain, _rows(plain, [1.0, 4.0])) == "2.50"
    swept = Config(seeds=2, sweep={"lr": [3e-4, 1e-3]})
    # runs: lr=3e-4 seeds 0, 1; then lr=1e-3 seeds 0, 1
    assert metrics_log.eval_text(swept, _rows(swept, [1.0, 3.0, 10.0, 20.0])) == (
        "lr=0.0003: 2.00; lr=0.001: 15.00")
    wide = Config(sweep={"lr": [1e-4, 2e-4, 3e-4, 4e-4, 5e-4]})
    assert metrics_log.eval_text(wide, _rows(wide, [5.0, 9.0, 1.0, 7.0, 3.0])) == (
        "best lr=0.0002: 9.00, worst lr=0.0003: 1.00 (of 5 grid points)")


def test_a_phase_says_what_it_does_then_how_long_it_took(capsys):
    with metrics_log.Phase("compiling the programs", "compiled") as phase:
        assert capsys.readouterr().out == "compiling the programs ...\n"  # before the wait
    assert phase.seconds >= 0
    assert capsys.readouterr().out == f"compiled in {phase.seconds:.1f} s\n"
    with metrics_log.Phase("compiling", "compiled", enabled=False):
        pass
    assert capsys.readouterr().out == ""


def _next_commands(lines):
    """The `next:` line's commands as printed, each split as a shell would."""
    import shlex

    text = lines[-1].removeprefix("next: ")
    return [shlex.split(part.strip().rsplit(" (", 1)[0]) for part in text.split("),")]


def test_the_next_line_offers_only_commands_that_are_accepted_as_printed():
    from catsac_jax import render

    swept = Config(seeds=2, run_dir="runs/my sweep", sweep={"lr": [3e-4, 1e-3], "beta": [0.5]})
    lines = metrics_log.done_lines(swept, _rows(swept, [1.0, 3.0, 10.0, 20.0]), 1000, 1.0, 2.0,
                                   "4 runs", drawable=True)
    plotted, evaluated, rendered = _next_commands(lines)
    assert plotted[:3] == ["python", "-m", "catsac_jax.plot"] and plotted[3] == "runs/my sweep"
    assert evaluated[2:4] == ["catsac_jax.evaluate", "runs/my sweep"]
    # render draws one run: a swept key with several values is given (its first value)
    run_dir, options, point = render._parse(rendered[3:])
    assert (run_dir, options, point) == ("runs/my sweep", {"format": "gif"}, {"lr": 3e-4})
    assert render.run_index(swept, swept.seed, point, render.OPTIONS) == 0
    assert "(a video of the first grid point)" in lines[-1]
    two = Config(run_dir="runs/b", sweep={"lr": [3e-4, 1e-3], "beta": [0.1, 0.5]})
    rendered = _next_commands(metrics_log.done_lines(two, _rows(two, [1.0, 2.0, 3.0, 4.0]), 1000,
                                                     1.0, 2.0, "4 runs", drawable=True))[2]
    _, _, point = render._parse(rendered[3:])
    assert point == {"lr": 3e-4, "beta": 0.1} and render.run_index(two, two.seed, point) == 0
    plain = Config(seeds=2, run_dir="runs/a")
    undrawable = metrics_log.done_lines(plain, _rows(plain, [1.0, 2.0]), 1000, 1.0, 2.0, "2 seeds",
                                        drawable=False)
    assert [c[2] for c in _next_commands(undrawable)] == ["catsac_jax.plot", "catsac_jax.evaluate"]
    drawn = metrics_log.done_lines(plain, _rows(plain, [1.0, 2.0]), 1000, 1.0, 2.0, "2 seeds",
                                   drawable=True)
    assert _next_commands(drawn)[2] == ["python", "-m", "catsac_jax.render", "runs/a", "format=gif"]


def test_a_diverged_run_s_rows_are_nan_and_left_out_of_the_finals_and_the_next_commands():
    """on_divergence=continue: a diverged run's row keeps its step, seed, grid point and speed,
    every other column NaN; the final returns, the progress and the done lines count the
    others; render is offered for a run that did not diverge, as render accepts it."""
    import math
    import shlex

    from catsac_jax import render

    swept = Config(seeds=2, run_dir="runs/s", sweep={"beta": [0.1, 0.5]})
    cols = ["step", "seed", "beta", "eval_return", "env_steps_per_s", "critic_loss", "alpha_level_0"]
    summary = {"critic_loss": [1.0, 2.0, 3.0, 4.0]}
    returns, table = np.array([[10.0], [20.0], [30.0], [40.0]]), np.zeros((4, 1))
    rows = metrics_log.rows(swept, cols, 2, 1000, summary, returns, table, None, 5.0, {0, 1})
    assert [r["seed"] for r in rows] == [0, 1, 0, 1] and [r["beta"] for r in rows] == [0.1, 0.1, 0.5, 0.5]
    for row in rows[:2]:  # the whole first grid point diverged
        assert row["step"] == 1000 and row["env_steps_per_s"] == 5.0
        assert all(math.isnan(row[c]) for c in ("eval_return", "critic_loss", "alpha_level_0"))
    assert rows[2] == {"step": 1000, "seed": 0, "beta": 0.5, "eval_return": 30.0,
                       "env_steps_per_s": 5.0, "critic_loss": 3.0, "alpha_level_0": 1.0}
    points = metrics_log.final_by_point(swept, rows, 1000)
    assert points == [{"beta": 0.1, "final_eval_return_mean": None, "final_eval_return_std": None,
                       "final_seeds": 0},
                      {"beta": 0.5, "final_eval_return_mean": 35.0, "final_eval_return_std": 5.0,
                       "final_seeds": 2}]
    assert metrics_log.eval_text(swept, rows) == "beta=0.5: 35.00"
    diverged = {"beta=0.1, seed 0": {"first_nonfinite_step": 351},
                "beta=0.1, seed 1": {"first_nonfinite_step": 420}}
    lines = metrics_log.done_lines(swept, rows, 1000, 1.0, 2.0, "4 runs", True, diverged)
    assert lines[1:3] == ["  beta=0.1: eval_return nan (every seed diverged)",
                          "  beta=0.5: eval_return 35.00 +- 5.00 over 2 seed(s)"]
    assert lines[3] == ("  diverged (NaN from then on, left out above): beta=0.1, seed 0 from env "
                        "step 351; beta=0.1, seed 1 from env step 420 (diverged.json)")
    rendered = _next_commands(lines)[2]
    _, options, point = render._parse(rendered[3:])
    assert point == {"beta": 0.5} and render.run_index(swept, options.get("seed", swept.seed), point) == 2
    assert "(a video of beta=0.5, seed 0)" in lines[-1]
    plain = Config(seeds=2, seed=3, run_dir="runs/p")
    rows = metrics_log.rows(plain, cols[:2] + cols[3:], 2, 1000, {"critic_loss": [1.0, 2.0]},
                            np.array([[10.0], [20.0]]), np.zeros((2, 1)), None, 5.0, {0})
    lines = metrics_log.done_lines(plain, rows, 1000, 1.0, 2.0, "2 seeds", True,
                                   {"3": {"first_nonfinite_step": 9}})
    assert lines[0].startswith("done: step 1000, eval_return 20.00 +- 0.00 over 1 seed(s),")
    rendered = _next_commands(lines)[2]
    assert shlex.join(rendered) == "python -m catsac_jax.render runs/p seed=4 format=gif"
    assert render._parse(rendered[3:])[1] == {"seed": 4, "format": "gif"}
    assert "(a video of seed 4)" in lines[-1]
    assert metrics_log.eval_text(plain, rows) == "20.00"
    assert metrics_log.final_return([math.nan, math.nan]) == (None, None, 0)


def test_a_metrics_file_that_cannot_be_rewritten_on_resume_leaves_no_half_copy(tmp_path, monkeypatch):
    """A resume rewrites metrics.csv up to its checkpoint into a temporary file: a full disk
    there stops the run in one line, metrics.csv as it was and no temporary file beside it."""
    import pytest

    from catsac_jax.host.stops import RunStopped

    (tmp_path / "metrics.csv").write_text("step,seed\n100,0\n")

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(metrics_log.os, "fsync", full)
    with pytest.raises(RunStopped, match=r"^the metrics could not be written .*then python -m "
                                         r"catsac_jax\.train resume=r$"):
        metrics_log.MetricsLog(str(tmp_path), Config(), ["step", "seed"], [{"step": 100, "seed": 0}],
                               100, True, "resume=r")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.csv"]
    assert (tmp_path / "metrics.csv").read_text() == "step,seed\n100,0\n"
