"""The env families beyond brax.envs: MuJoCo Playground's DeepMind Control Suite (`dmc/<task>`)
and a user's own factory (`module:callable`), their one-line refusals, and a short DMC run that
trains, evaluates, checkpoints and resumes as a Brax run does."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

from catsac_jax import envs, render, train
from catsac_jax.config import DEFAULT_EPISODE_LENGTH, ConfigError
from catsac_jax.tools import viewer
from tests.helpers import REPO, cli_env, metrics, run_and_resumed_copy, tiny_config

pytestmark = pytest.mark.slow  # builds Playground envs and trains


@pytest.mark.parametrize("name, backend, message", [
    ("dmc/CheetahWalk", "mjx", "env=dmc/CheetahWalk is not a DeepMind Control Suite task of "
                               "MuJoCo Playground; choose one of: dmc/AcrobotSwingup"),
    ("dmc/Go1JoystickFlatTerrain", "mjx", "need MuJoCo Menagerie robot assets, which Playground "
                                          "clones from GitHub"),
    ("dmc/CartpoleBalance", "spring", "backend=spring: dmc/ envs run on MJX only"),
    ("no_such_module_xyz:make", "mjx", "module no_such_module_xyz cannot be imported "
                                       "(ModuleNotFoundError"),
    ("tests.user_envs:make_nothing", "mjx", "module tests.user_envs has no callable make_nothing"),
    ("tests.user_envs:", "mjx", "a user env is module:callable"),
    ("antt", "mjx", "env=antt is not a Brax environment; choose one of: "),
])
def test_names_that_are_not_envs_are_one_line_errors(name, backend, message):
    with pytest.raises(ConfigError) as err:
        envs.check(name, backend)
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("name, message", [
    ("tests.user_envs:make_not_an_env", "returned a dict, not a Brax or Playground env (it has "
                                        "no reset, step, action_size)"),
    ("tests.user_envs:make_dict_obs", "its observation is {'state': (2,)}, not one flat vector"),
    ("tests.user_envs:make_raises", "env=tests.user_envs:make_raises: calling it raised "
                                    "RuntimeError: no simulator here"),
])
def test_objects_that_are_not_usable_envs_are_one_line_errors(name, message):
    with pytest.raises(ConfigError) as err:
        envs.make(name, "mjx")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_user_factory_that_builds_a_brax_model_brings_no_brax_warning():
    """Brax warns on every MJCF load that it is unmaintained; a user's factory that loads one
    must not put those two lines before the run's one-line error or its progress."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(ConfigError, match="not one flat vector"):
            envs.make("tests.user_envs:make_pendulum_dict_obs", "mjx")
    # (JAX's and MJX's DeprecationWarnings, hidden outside tests, are not ours to filter)
    assert [str(w.message) for w in caught if w.category is UserWarning] == []


def test_every_dmc_task_keeps_our_episode_length_and_no_action_repeat():
    """DMC's own defaults (1000 steps, action repeat 1) are the trainer's: if Playground ever
    changes one, this fails and the default must follow."""
    suite = envs._playground().dm_control_suite
    assert len(envs.dmc_names()) >= 20
    for name in envs.dmc_names():  # as env= takes them
        assert name.startswith("dmc/")
        envs.check(name, "mjx")
        cfg = suite.get_default_config(name.removeprefix("dmc/"))
        assert (cfg.episode_length, cfg.action_repeat) == (DEFAULT_EPISODE_LENGTH, 1), name


def test_a_user_factory_trains_like_the_brax_env_it_returns(tmp_path):
    mine = train.run(tiny_config(env="tests.user_envs:make_fast", algo="sac", total_steps=200,
                                 run_dir=str(tmp_path / "mine"), **_TINY), progress=False)
    brax = train.run(tiny_config(env="fast", algo="sac", total_steps=200,
                                 run_dir=str(tmp_path / "brax"), **_TINY), progress=False)
    assert metrics(mine.run_dir) == metrics(brax.run_dir)


_TINY = dict(buffer_size=1000, episode_length=50, learning_starts=100, eval_every=100,
             checkpoint_every=100, curiosity_update_every=50, curiosity_batches=3, eval_episodes=2)


@pytest.fixture(scope="module")
def dmc_runs(tmp_path_factory):
    """SAC on dmc/CartpoleBalance for 300 steps, and a copy of it cut back to its step-200
    checkpoint, resumed to 300."""
    tmp = tmp_path_factory.mktemp("dmc")
    cfg = tiny_config(env="dmc/CartpoleBalance", algo="sac", total_steps=300, **_TINY)
    return run_and_resumed_copy(cfg, tmp, cut_at=200)


def test_a_dmc_run_evaluates_and_its_resume_equals_the_uninterrupted_run(dmc_runs):
    whole, resumed = dmc_runs
    returns = [float(r["eval_return"]) for r in whole.rows]
    # CartpoleBalance pays up to 1 per step: 50-step evaluation episodes return (0, 50]
    assert len(returns) == 3 and all(0 < r <= 50 for r in returns)
    assert all(np.isfinite(float(r["critic_loss"])) for r in whole.rows if int(r["step"]) > 100)
    assert resumed.step == 300
    assert metrics(resumed.run_dir) == metrics(whole.run_dir)


def test_a_dmc_run_renders_as_html_and_gif(dmc_runs, tmp_path, capsys, monkeypatch):
    whole, _ = dmc_runs
    page, scenes = tmp_path / "cartpole.html", []
    original = viewer.page
    monkeypatch.setattr(viewer, "page", lambda scene, title: scenes.append(json.loads(scene))
                        or original(scene, title))
    assert render.main([whole.run_dir, "steps=20", f"out={page}"]) == 0
    assert "episode return" in capsys.readouterr().out and page.stat().st_size > 0
    (scene,) = scenes  # the DMC model's bodies, posed from the MJX data of every step
    assert {"cart", "pole_1"} <= set(scene["geoms"]) and len(scene["states"]["x"]) == 21
    assert np.asarray(scene["states"]["x"][0]["pos"]).shape == (2, 3)
    gif = tmp_path / "cartpole.gif"
    proc = subprocess.run([sys.executable, "-m", "catsac_jax.render", whole.run_dir, "steps=20",
                           "format=gif", f"out={gif}"], capture_output=True, text=True,
                          cwd=REPO, env=cli_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    frames = Image.open(gif)
    assert frames.size == (480, 360) and frames.n_frames > 1
    frames.seek(frames.n_frames - 1)
    assert np.asarray(frames.convert("RGB")).std() > 5  # something drawn
