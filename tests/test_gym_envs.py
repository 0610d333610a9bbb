"""Gymnasium's MuJoCo tasks (`env=gym/<id>`): our env against Gymnasium's own trajectories,
bit for bit; its time limits; its refusals; and a short run that trains, evaluates, resumes
exactly and renders. (The argument refusals are also in test_reliability's table.)"""

import json
import subprocess
import sys

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.spaces import Box
from PIL import Image

from catsac_jax import envs, gym_tasks, render
from catsac_jax.config import Config, ConfigError, resolve
from catsac_jax.envs import gym as gym_envs
from catsac_jax.tools import viewer
from tests.helpers import REPO, cli_env, metrics, run_and_resumed_copy, tiny_config

pytestmark = pytest.mark.slow  # steps MuJoCo through compiled programs and trains

STEPS = 520  # per env, two envs side by side: resets by termination and by the time limit


def _scaled(space, action):
    """Our map of an action in [-1, 1] onto the task's bounds (Stable-Baselines3's)."""
    low = space.low.astype(np.float64)
    return low + (np.clip(action.astype(np.float64), -1.0, 1.0) + 1.0) * ((space.high - space.low) / 2.0)


def _ours(name, key, actions, reset_keys, episode_length):
    """Transitions [T, N] of our env under `actions` [T, N, A], in one compiled scan."""
    env = envs.make(name, "mjx")

    def run(key, actions, reset_keys):
        def body(state, inputs):
            state, transition, done, _ = envs.step(env, state, *inputs, episode_length)
            return state, (transition, done)

        return jax.lax.scan(body, envs.reset(env, key, actions.shape[1]), (actions, reset_keys))[1]

    return jax.device_get(jax.jit(run)(key, actions, reset_keys))


def _seed(key) -> int:
    """The reset seed a key stands for, written out: its two uint32 words as one 64-bit number
    (high word first), independently of `gym_envs.seed_of`."""
    high, low = (int(w) for w in np.asarray(key, np.uint32))
    return high * 2**32 + low


def test_the_key_to_seed_mapping_is_pinned():
    assert gym_envs.seed_of(np.array([1, 2], np.uint32)) == 2**32 + 2
    assert gym_envs.seed_of(np.array([0, 7], np.uint32)) == 7
    assert gym_envs.seed_of(np.array([2**32 - 1, 0], np.uint32)) == (2**32 - 1) * 2**32
    key = np.asarray(jax.random.PRNGKey(7))
    assert gym_envs.seed_of(key) == _seed(key)


def _gymnasium(gym_id, first_seeds, actions, reset_seeds, episode_length):
    """The same transitions from Gymnasium's own env and `reset(seed)`: (obs, reward,
    terminated, next_obs) [T, N] in float64."""
    steps, n = actions.shape[:2]
    out = {k: [[None] * n for _ in range(steps)] for k in ("obs", "reward", "terminated", "next_obs")}
    for j in range(n):
        env = gymnasium.make(gym_id).unwrapped  # Gymnasium's env, not ours
        obs, _ = env.reset(seed=first_seeds[j])
        length = 0
        for t in range(steps):
            nxt, reward, terminated, _, _ = env.step(_scaled(env.action_space, actions[t, j]))
            out["obs"][t][j], out["next_obs"][t][j] = obs, nxt
            out["reward"][t][j], out["terminated"][t][j] = reward, terminated
            length += 1
            obs = nxt
            if terminated or length == episode_length:
                obs, _ = env.reset(seed=reset_seeds[t][j])
                length = 0
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("gym_id, episode_length", [
    ("Hopper-v5", 1000), ("Ant-v5", 1000), ("HalfCheetah-v5", 200), ("Humanoid-v5", 1000),
    ("Walker2d-v5", 1000), ("Reacher-v5", 50), ("Pusher-v5", 100),
])
def test_our_env_steps_and_resets_as_gymnasium_does_bit_for_bit(gym_id, episode_length):
    """Reset from a key, 520 steps of random actions in two envs, with auto-resets: every
    observation, reward and termination equals Gymnasium's (its float64, rounded to our
    float32). Ant and Humanoid read kinematics of the last RK4 stage before each step, which
    only a carried state of the last substep reproduces; HalfCheetah, Reacher and Pusher
    never terminate and reset at the time limit instead."""
    action_size = gymnasium.make(gym_id).action_space.shape[0]
    key = jax.random.PRNGKey(7)
    k_reset, k_act, k_keys = jax.random.split(key, 3)
    actions = jax.random.uniform(k_act, (STEPS, 2, action_size), jnp.float32, -1.0, 1.0)
    reset_keys = jax.random.split(k_keys, STEPS * 2).reshape(STEPS, 2, 2)
    transition, done = _ours(gym_tasks.PREFIX + gym_id, k_reset, actions, reset_keys, episode_length)

    first = [_seed(k) for k in np.asarray(jax.random.split(k_reset, 2))]
    later = [[_seed(k) for k in row] for row in np.asarray(reset_keys)]
    ref = _gymnasium(gym_id, first, np.asarray(actions), later, episode_length)
    np.testing.assert_array_equal(transition.obs, ref["obs"].astype(np.float32))
    np.testing.assert_array_equal(transition.next_obs, ref["next_obs"].astype(np.float32))
    np.testing.assert_array_equal(transition.reward, ref["reward"].astype(np.float32))
    np.testing.assert_array_equal(transition.terminated, ref["terminated"].astype(bool))
    episodes = int(done.sum())
    assert episodes >= 4, episodes  # the resets were exercised
    if gym_id in ("HalfCheetah-v5", "Reacher-v5", "Pusher-v5"):
        assert not transition.terminated.any() and transition.truncated.sum() == episodes


def test_reset_is_a_pure_function_of_the_key():
    env = envs.make("gym/Hopper-v5", "mjx")
    reset = jax.jit(jax.vmap(env.reset))
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    first, again = reset(keys), reset(keys)
    np.testing.assert_array_equal(first.obs, again.obs)
    np.testing.assert_array_equal(first.pipeline_state, again.pipeline_state)
    assert len({tuple(np.asarray(o)) for o in first.obs}) == 3  # each key its own start
    assert first.pipeline_state.dtype == jnp.uint32 and first.obs.dtype == jnp.float32
    assert first.obs.shape == (3, env.observation_size) == (3, 11)


def test_episode_length_defaults_to_gymnasium_s_time_limit():
    assert resolve(Config(env="gym/Reacher-v5")).episode_length == 50
    assert resolve(Config(env="gym/Pusher-v5")).episode_length == 100
    assert resolve(Config(env="gym/Hopper-v5")).episode_length == 1000
    assert resolve(Config(env="gym/Reacher-v5", episode_length=30)).episode_length == 30
    assert resolve(Config()).episode_length == 1000  # Brax's tasks
    for name in gym_tasks.names():
        limit = gymnasium.registry[name.removeprefix("gym/")].max_episode_steps
        assert gym_tasks.time_limit(name) == limit


def test_a_gym_run_records_the_backend_it_steps():
    """Gymnasium's own MuJoCo, whatever the default backend=mjx says; Brax's other backends are
    refused, and so is `mujoco` for the envs that have backends."""
    assert resolve(Config(env="gym/Hopper-v5")).backend == "mujoco"
    assert resolve(Config(env="gym/Hopper-v5", backend="mujoco")).backend == "mujoco"
    assert resolve(Config(env="ant")).backend == "mjx"
    for backend in ("mujoco", "mjx"):  # mjx: what gym/ runs recorded before, still resumable
        envs.check("gym/Hopper-v5", backend)
    with pytest.raises(ConfigError, match="backend=generalized: gym/ envs step Gymnasium's own MuJoCo"):
        envs.check("gym/Hopper-v5", "generalized")
    with pytest.raises(ConfigError, match=r"backend=mujoco is not one of: .*\(mujoco: gym/ envs only\)"):
        envs.check("ant", "mujoco")


def test_every_listed_task_is_a_flat_vector_mujoco_env():
    names = gym_tasks.names()
    assert {f"gym/{t}-v5" for t in ("Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid",
                                    "HumanoidStandup", "InvertedPendulum",
                                    "InvertedDoublePendulum", "Pusher", "Reacher",
                                    "Swimmer")} <= set(names)
    assert not [n for n in names if n.endswith(("-v2", "-v3"))]  # mujoco-py's
    for name in names:  # each is Gymnasium's MuJoCo env, with a flat observation
        spec = gymnasium.registry[name.removeprefix("gym/")]
        entry = spec.entry_point if isinstance(spec.entry_point, str) else spec.entry_point.__module__
        assert entry.startswith("gymnasium.envs.mujoco"), (name, entry)
        envs.check(name, "mjx")
    # ...and what is not one is refused by the same check, in one line
    for other in ("gym/CartPole-v1", "gym/Pendulum-v1", "gym/Hopper-v2"):
        assert other not in names
        with pytest.raises(ConfigError) as err:
            envs.check(other, "mjx")
        assert "\n" not in str(err.value) and other in str(err.value)


def test_an_image_observation_is_a_one_line_error(monkeypatch):
    real = gym_envs._make_gymnasium

    def with_pixels(gym_id):
        env = real(gym_id)
        env.observation_space = Box(0, 255, (64, 64, 3), np.uint8)
        return env

    monkeypatch.setattr(gym_envs, "_make_gymnasium", with_pixels)
    with pytest.raises(ConfigError, match=r"env=gym/Hopper-v5: its observation is Box\(0, 255, "
                                          r"\(64, 64, 3\), uint8\), not one flat vector"):
        envs.make("gym/Hopper-v5", "mjx")


def test_without_gymnasium_the_command_line_says_how_to_install_it(tmp_path):
    code = ("import sys; sys.modules['gymnasium'] = None\n"  # as if it were not installed
            "from catsac_jax import train; sys.exit(train.main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, "env=gym/Hopper-v5"], capture_output=True,
                          text=True, cwd=tmp_path, env=cli_env(), timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: gym/ envs need Gymnasium (")
    assert proc.stderr.strip().endswith("pip install 'catsac_jax[gym]', or make install")
    assert len(proc.stderr.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []


def test_loading_halfcheetah_prints_nothing(capfd):
    """MuJoCo 4 prints a deprecation notice for HalfCheetah's XML from C; it is not the user's."""
    gym_envs._make_gymnasium("HalfCheetah-v5")
    assert capfd.readouterr().err == ""


_TINY = dict(buffer_size=1000, episode_length=100, learning_starts=100, eval_every=100, checkpoint_every=100,
             curiosity_update_every=50, curiosity_batches=3, eval_episodes=2)


@pytest.fixture(scope="module")
def gym_runs(tmp_path_factory):
    """CAT-SAC on gym/Hopper-v5, 2 seeds (one per device: two callback threads at once), 300
    steps; and a copy cut back to its step-200 checkpoint, resumed to 300."""
    tmp = tmp_path_factory.mktemp("gym")
    cfg = tiny_config(env="gym/Hopper-v5", algo="catsac", seeds=2, total_steps=300, **_TINY)
    return run_and_resumed_copy(cfg, tmp, cut_at=200)


def test_a_gym_run_trains_and_its_resume_equals_the_uninterrupted_run(gym_runs):
    whole, resumed = gym_runs
    assert whole.devices == 2 and resumed.step == 300
    rows = whole.rows
    assert len(rows) == 6 and all(np.isfinite(float(r["eval_return"])) for r in rows)
    # Hopper pays ~1 per step alive; an episode is at most 100 steps here.
    assert all(0 < float(r["eval_return"]) < 400 for r in rows)
    assert all(float(r["episodes"]) > 0 for r in rows)
    # it learned: one update per env step from learning_starts on, and the temperature (1.0
    # at the start) and the critics moved (a no-op update would leave both)
    cfg = whole.config
    assert cfg.backend == "mujoco"  # and so is its config.yaml: the resumed copy read it back
    updates = np.asarray(whole.state.learner.updates)
    assert updates.tolist() == [cfg.total_steps - cfg.learning_starts + 1] * 2
    last = [r for r in rows if int(r["step"]) == cfg.total_steps]
    assert all(float(r["alpha_mean"]) != 1.0 and np.isfinite(float(r["critic_loss"])) for r in last)
    assert len({r["q_mean"] for r in rows if r["q_mean"] != ""}) > 2
    assert metrics(resumed.run_dir) == metrics(whole.run_dir)


def test_a_gym_run_renders_as_html_and_gif(gym_runs, tmp_path, capsys, monkeypatch):
    whole, _ = gym_runs
    page, scenes = tmp_path / "hopper.html", []
    original = viewer.page
    monkeypatch.setattr(viewer, "page", lambda scene, title: scenes.append(json.loads(scene))
                        or original(scene, title))
    assert render.main([whole.run_dir, "steps=20", f"out={page}"]) == 0
    printed = capsys.readouterr().out
    assert "episode return" in printed and page.stat().st_size > 0
    (scene,) = scenes  # Gymnasium's Hopper bodies, posed from the carried MuJoCo states
    assert {"torso", "thigh", "leg", "foot"} <= set(scene["geoms"])
    steps = int(printed.split(" over ")[1].split()[0])
    assert len(scene["states"]["x"]) == steps + 1
    poses = np.asarray([s["pos"] for s in scene["states"]["x"]])
    assert poses.shape[1:] == (4, 3) and np.ptp(poses[:, 0, 2]) > 0  # the torso moves
    gif = tmp_path / "hopper.gif"
    proc = subprocess.run([sys.executable, "-m", "catsac_jax.render", whole.run_dir, "steps=20",
                           "format=gif", f"out={gif}"], capture_output=True, text=True,
                          cwd=REPO, env=cli_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    frames = Image.open(gif)
    assert frames.size == (480, 360) and frames.n_frames > 1
    assert np.asarray(frames.convert("RGB")).std() > 5  # something drawn


def test_the_pure_callback_path_of_other_platforms_gives_the_same_trajectory(monkeypatch):
    """On a CPU the host calls go through buffer_callback; a GPU takes the pure_callback
    branch of `platform_dependent`. Forced here, both give one trajectory bit for bit."""
    key = jax.random.PRNGKey(1)
    actions = jax.random.uniform(key, (60, 2, 3), jnp.float32, -1.0, 1.0)
    reset_keys = jax.random.split(key, 120).reshape(60, 2, 2)
    on_cpu = _ours("gym/Hopper-v5", key, actions, reset_keys, 1000)
    monkeypatch.setattr(jax.lax, "platform_dependent", lambda *args, default, **_: default(*args))
    traced, real = [], jax.pure_callback
    monkeypatch.setattr(jax, "pure_callback", lambda *a, **k: traced.append(1) or real(*a, **k))
    elsewhere = _ours("gym/Hopper-v5", key, actions, reset_keys, 1000)
    assert len(traced) == 2  # the reset and the step went through pure_callback
    jax.tree.map(np.testing.assert_array_equal, on_cpu, elsewhere)
    assert on_cpu[1].sum() >= 1  # a reset within the 60 steps


def test_evaluation_returns_equal_gymnasium_episodes_and_skip_ended_ones(monkeypatch):
    """envs.evaluate on a gym env (which steps only the episodes still running) against
    Gymnasium's own episodes under the same policy: the returns bit for bit, the steps as
    many as the longest episode; ended episodes are not stepped."""
    env = envs.make("gym/Hopper-v5", "mjx")
    policy = lambda obs: jnp.clip(obs[..., 5:8] * 0.5, -1.0, 1.0)  # exact in any layout
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    stepped = []
    real = env._host_step
    monkeypatch.setattr(env, "_host_step", lambda outs, state, action, active=None: (
        stepped.append(int(np.asarray(active).sum())), real(outs, state, action, active))[1])
    returns, steps = jax.device_get(jax.jit(
        lambda k: envs.evaluate(env, policy, k, 3, 200))(keys))
    lengths = []
    for s, key in enumerate(np.asarray(keys)):
        for e, episode_key in enumerate(np.asarray(jax.random.split(key, 3))):
            ref = gymnasium.make("Hopper-v5").unwrapped
            obs, _ = ref.reset(seed=gym_envs.seed_of(episode_key))
            total, length = np.float32(0.0), 0
            while length < 200:
                action = np.asarray(policy(jnp.asarray(obs, jnp.float32)))
                obs, reward, terminated, _, _ = ref.step(_scaled(ref.action_space, action))
                total, length = total + np.float32(reward), length + 1
                if terminated:
                    break
            assert returns[s, e] == total, (s, e)
            lengths.append(length)
    assert int(steps) == max(lengths) and min(lengths) < max(lengths)
    assert sum(stepped) == sum(lengths)  # no step of an ended episode


def test_a_model_brax_s_viewer_cannot_load_is_one_line_pointing_to_gif(gym_runs, tmp_path,
                                                                        capsys, monkeypatch):
    from brax.io import mjcf

    def refuses(model):
        raise NotImplementedError("mjtSolver.mjSOL_PGS")

    monkeypatch.setattr(mjcf, "load_model", refuses)
    page = tmp_path / "hopper.html"
    assert render.main([gym_runs[0].run_dir, "steps=5", f"out={page}"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == ("error: Brax's HTML viewer cannot load this model (NotImplementedError: "
                   "mjtSolver.mjSOL_PGS): use format=gif")
    assert not page.exists() and not list(tmp_path.iterdir())
