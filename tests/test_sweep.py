"""Hyperparameter grids (`sweep.<key>=`): one vmapped program whose grid points train exactly as
separate runs would."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from catsac_jax import config, rundir, train
from catsac_jax.config import Config, ConfigError, grid, resolve, runs
from catsac_jax.host import cli, metrics_log
from tests.helpers import SWEPT_BETAS as BETAS

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)


def _values(rows):
    return np.array([[np.nan if v == "" else float(v) for k, v in r.items()
                      if k not in metrics_log.TIMING_COLUMNS and k != "beta"] for r in rows])


def test_each_grid_point_equals_its_separate_run(sweep_runs):
    swept, alone = sweep_runs
    for beta in BETAS:
        point_rows = [r for r in swept.rows if r["beta"] == beta]
        assert [(r["step"], r["seed"]) for r in point_rows] == \
            [(r["step"], r["seed"]) for r in alone[beta].rows]
        # Bitwise where XLA allows: the program holds 4 runs instead of 2 (2 per device
        # instead of 1), which may change the vectorisation of a reduction in the last bits.
        np.testing.assert_allclose(_values(point_rows), _values(alone[beta].rows),
                                   rtol=1e-4, atol=1e-6, equal_nan=True)
    # ...and the points really differ: beta reaches the X-RND loss.
    a, b = ([r["curiosity_loss"] for r in swept.rows if r["beta"] == beta] for beta in BETAS)
    assert not np.allclose(a, b)


def test_rows_carry_the_grid_values_and_summary_has_each_point(sweep_runs):
    swept, alone = sweep_runs
    assert list(swept.rows[0])[:4] == ["step", "seed", "beta", "eval_return"]
    assert [(r["beta"], r["seed"]) for r in swept.rows[:4]] == [(0.1, 0), (0.1, 1), (0.5, 0), (0.5, 1)]
    summary = json.load(open(f"{swept.run_dir}/summary.json"))
    # no mean over the grid's different hyperparameters, only each point's
    assert "final_eval_return_mean" not in summary and len(summary["points"]) == 2
    for point, beta in zip(summary["points"], BETAS, strict=True):
        final = [r["eval_return"] for r in alone[beta].rows if r["step"] == 300]
        assert point["beta"] == beta
        np.testing.assert_allclose(point["final_eval_return_mean"], np.mean(final), rtol=1e-4)
    assert rundir.load_config(f"{swept.run_dir}/config.yaml").sweep == {"beta": BETAS}


def test_swept_hyperparameters_are_per_run_leaves(sweep_runs):
    swept, _ = sweep_runs
    hp = jax.device_get(swept.state.learner.hp)
    np.testing.assert_allclose(hp.beta, [0.1, 0.1, 0.5, 0.5])
    np.testing.assert_allclose(hp.lr, [3e-4] * 4)


def test_grid_is_the_product_in_key_order_with_keys_shared_across_points():
    cfg = resolve(Config(seeds=2, sweep={"beta": [0.1, 0.5], "lr": [1e-3, 3e-4, 1e-4]}))
    points = grid(cfg)
    assert runs(cfg) == 12 and len(points) == 6
    assert points[:4] == [{"beta": 0.1, "lr": 1e-3}, {"beta": 0.1, "lr": 3e-4},
                          {"beta": 0.1, "lr": 1e-4}, {"beta": 0.5, "lr": 1e-3}]
    assert config.run_names(cfg)[:3] == ["beta=0.1, lr=0.001, seed 0", "beta=0.1, lr=0.001, seed 1",
                                        "beta=0.1, lr=0.0003, seed 0"]
    # distinct values never share a name (a 6-digit format would print both as 0.000123457)
    close = resolve(Config(sweep={"lr": [0.00012345678, 0.00012345679]}))
    assert len(set(config.run_names(close))) == 2
    assert grid(Config()) == [{}] and config.run_names(Config(seeds=2)) == ["0", "1"]


def test_parse_sweep_and_its_errors():
    cfg, given = cli.parse_args(["sweep.beta=0.1,0.5", "sweep.tau=0.01,0.005", "seeds=2"])
    assert cfg.sweep == {"beta": [0.1, 0.5], "tau": [0.01, 0.005]} and "sweep" in given
    with pytest.raises(ConfigError, match="given twice"):
        cli.parse_args(["sweep.beta=0.1", "sweep.beta=0.2"])
    with pytest.raises(ConfigError, match="only the intrinsic bonus"):
        resolve(Config(algo="sac", sweep={"bonus_scale": [0.1, 1.0]}))
    resolve(Config(algo="sac", bonus="rnd", sweep={"bonus_scale": [0.1, 1.0]}))  # fine


def test_a_stopped_sweep_resumes_from_python_to_the_uninterrupted_rows(sweep_runs, tmp_path):
    """`run(Config(resume=...))` (no `given`): the saved grid is kept, and the resumed rows are
    bitwise those of the uninterrupted run."""
    swept, _ = sweep_runs
    part = dataclasses.replace(swept.config, run_dir=str(tmp_path / "part"), total_steps=200,
                               checkpoint_every=100)
    train.run(part, progress=False)
    resumed = train.run(Config(resume=str(tmp_path / "part"), total_steps=300), progress=False)
    assert resumed.config.sweep == {"beta": BETAS}
    np.testing.assert_array_equal(_values(resumed.rows), _values(swept.rows))


def test_resume_keeps_the_grid(sweep_runs, tmp_path):
    swept, _ = sweep_runs
    with pytest.raises(ConfigError, match="sweep=.* differs from the resumed run's"):
        train.run(dataclasses.replace(Config(resume=swept.run_dir), sweep={"beta": [0.2, 0.3]}),
                  given={"resume", "sweep"}, progress=False)
