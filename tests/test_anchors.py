"""The sparse anchor task (reward=anchors): the reward counts the anchors the torso passes,
exactly, on a scripted trajectory; each pays once per episode; the observation gains the torso's
(x, z); on a real Brax env it agrees with the physics; bad configs are one line."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from flax import struct

from catsac_jax import envs
from catsac_jax.config import Config, ConfigError, resolve
from catsac_jax.envs import anchors
from tests.helpers import cli, metrics, tiny_args


@struct.dataclass
class _Pose:
    pos: jnp.ndarray  # [bodies, 3]


@struct.dataclass
class _Physics:
    x: _Pose


class _Slider:
    """A stand-in locomotion env: the torso (body 0) moves along x by action[0] per step, at
    height 0.5; its own reward (7) must never reach the agent."""

    action_size = 1

    def __init__(self, start_x: float = 0.0):
        self.start_x = start_x

    def _state(self, x, obs):
        pos = jnp.stack([jnp.stack([x, jnp.float32(0.0), jnp.float32(0.5)]), jnp.zeros(3)])
        return State(pipeline_state=_Physics(_Pose(pos)), obs=obs, reward=jnp.float32(7.0),
                     done=jnp.float32(0.0))

    def reset(self, rng):
        return self._state(jnp.float32(self.start_x), jnp.full((3,), 9.0))

    def step(self, state, action):
        assert state.obs.shape == (3,)  # the inner env sees its own observation
        return self._state(state.pipeline_state.x.pos[0, 0] + action[0], state.obs + 1.0)


# x after each step: 0.25 0.75 0.25 1.0 2.25 1.5 2.0 (dyadic: exact in float32). Anchors every
# 0.5 m: passed so far 0 1 1 2 4 4 4 (one exactly reached at 1.0 counts; going back and forth
# over an anchor pays once; 1.0 -> 2.25 passes two at once).
MOVES = [0.25, 0.5, -0.5, 0.75, 1.25, -0.75, 0.5]
REWARDS = [0, 1, 0, 1, 2, 0, 0]


def _rollout(env, moves):
    state, rewards, obs = env.reset(jax.random.PRNGKey(0)), [], []
    for move in moves:
        state = env.step(state, jnp.array([move], jnp.float32))
        rewards.append(float(state.reward))
        obs.append(np.asarray(state.obs))
    return state, rewards, obs


def test_reward_counts_the_anchors_passed_on_a_scripted_trajectory():
    env = anchors.AnchorReward(_Slider(), interval=0.5)
    first = env.reset(jax.random.PRNGKey(0))
    assert float(first.reward) == 0 and int(first.info[anchors.PASSED]) == 0
    np.testing.assert_array_equal(first.obs, [9, 9, 9, 0, 0.5])
    state, rewards, obs = _rollout(env, MOVES)
    assert rewards == REWARDS
    assert int(state.info[anchors.PASSED]) == sum(REWARDS) == 4
    xs = np.cumsum(MOVES)
    np.testing.assert_array_equal([o[-2] for o in obs], xs)  # the torso x, appended
    np.testing.assert_array_equal([o[-1] for o in obs], 0.5)  # and its height
    np.testing.assert_array_equal([o[:-2] for o in obs], [[10 + i] * 3 for i in range(len(MOVES))])


def test_anchors_behind_the_start_pay_nothing():
    env = anchors.AnchorReward(_Slider(start_x=1.25), interval=0.5)
    assert int(env.reset(jax.random.PRNGKey(0)).info[anchors.PASSED]) == 2
    _, rewards, _ = _rollout(env, [0.25, 0.5, -2.0, 1.0])  # x: 1.5 2.0 0.0 1.0
    assert rewards == [1, 1, 0, 0]
    backwards = anchors.AnchorReward(_Slider(start_x=-0.75), interval=0.5)
    assert int(backwards.reset(jax.random.PRNGKey(0)).info[anchors.PASSED]) == 0
    assert _rollout(backwards, [0.5, 0.5, 0.25])[1] == [0, 0, 1]  # x: -0.25 0.25 0.5


def test_each_anchor_pays_once_per_episode_across_auto_resets():
    env = anchors.AnchorReward(_Slider(), interval=0.5)
    state = envs.reset(env, jax.random.PRNGKey(0), 2)
    step = jax.jit(lambda s, a, k: envs.step(env, s, a, k, episode_length=4))
    rewards = []
    for i, move in enumerate(MOVES + MOVES[:4]):
        keys = jax.random.split(jax.random.PRNGKey(i), 2)
        state, transition, _, _ = step(state, jnp.full((2, 1), move), keys)
        rewards.append(np.asarray(transition.reward))
    # Episodes of 4 steps, each from x = 0 with no anchor passed.
    # x: 0.25 0.75 0.25 1.0 | 1.25 0.5 1.0 1.25 | 0.5 0.0 0.75 (anchors every 0.5 m)
    expected = np.array([0, 1, 0, 1, 2, 0, 0, 0, 1, 0, 0], float)
    np.testing.assert_array_equal(np.stack(rewards), np.repeat(expected[:, None], 2, 1))


def test_agrees_with_the_physics_of_a_brax_env():
    interval = 0.1
    plain = envs.make("inverted_pendulum", "mjx")
    sparse = envs.make("inverted_pendulum", "mjx", reward="anchors", anchor_interval=interval)
    assert sparse.observation_size == plain.observation_size + 2
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    actions = jnp.ones((30, 4, 1))  # push the cart (its body 0) towards +x

    def rollout(env):  # (start x of body 0, then per step: obs, reward, body 0's position)
        def one(state, action):
            state = jax.vmap(env.step)(state, action)
            return state, (state.obs, state.reward, state.pipeline_state.x.pos[:, 0])
        first = jax.vmap(env.reset)(keys)
        return first.pipeline_state.x.pos[:, 0, 0], jax.lax.scan(one, first, actions)[1]

    # Both jitted: MJX run op by op compiles every op on its own (~25 CPU-s for one reset).
    start, (plain_obs, _, _) = jax.jit(lambda: rollout(plain))()
    _, (obs, reward, torso) = jax.tree.map(np.asarray, jax.jit(lambda: rollout(sparse))())
    np.testing.assert_allclose(obs[..., :-2], plain_obs, atol=1e-6)
    np.testing.assert_allclose(obs[..., -2:], torso[..., [0, 2]], atol=1e-6)
    start = np.asarray(start)
    passed = np.maximum.accumulate(np.maximum(np.floor(np.vstack([start, torso[..., 0]]) / interval), 0), 0)
    np.testing.assert_array_equal(reward, np.diff(passed, axis=0))
    assert reward.sum() > 0


def test_bad_anchor_configs_are_refused():
    with pytest.raises(ConfigError, match="not one of: dense, anchors"):
        resolve(Config(reward="sparse"))
    with pytest.raises(ConfigError, match="anchor_interval=0.0 must be > 0"):
        resolve(Config(reward="anchors", anchor_interval=0.0))
    with pytest.raises(ConfigError, match="reward=anchors needs a brax.envs env"):
        envs.check("dmc/CheetahRun", "mjx", "anchors")
    with pytest.raises(ConfigError, match="reward=anchors needs a brax.envs env"):
        envs.check("tests.user_envs:make_fast", "mjx", "anchors")


@pytest.mark.slow
def test_a_run_trains_on_anchors(tmp_path):
    done = cli(*tiny_args(env="inverted_pendulum", reward="anchors", anchor_interval=0.05,
                          algo="sac", total_steps=200, eval_episodes=1, run_dir=tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    config = (tmp_path / "run" / "config.yaml").read_text()
    assert "reward: anchors" in config and "anchor_interval: 0.05" in config
    returns = [float(r["eval_return"]) for r in metrics(tmp_path / "run")]
    assert returns and all(r == int(r) >= 0 for r in returns)  # one episode: whole anchors
