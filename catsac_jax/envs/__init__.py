"""Vectorised environments with auto-reset that keep termination and truncation apart.

Four families, told apart by the name (`env=`):
- a `brax.envs` name (`ant`, `halfcheetah`, ...), on `backend=`;
- `dmc/<Name>`: a MuJoCo Playground DeepMind Control Suite task (`dmc/CheetahRun`), run with
  MJX's JAX implementation (`impl=jax`, which every device has);
- `gym/<id>`: a Gymnasium MuJoCo task (`gym/Hopper-v5`), stepped by Gymnasium and MuJoCo's C
  library on the host, called from the compiled program (`gym_envs`);
- `package.module:factory`: a user's callable returning a Brax or Playground env.
All share one interface (`reset(key) -> state`, `step(state, action) -> state` with `obs`,
`reward`, `done`; `action_size`). Their own training wrappers are never applied: Brax's
replace the observation of a finished episode with the reset one, so the true s' of a
time-limit truncation is lost. Here `step` returns the transition with the true next
observation first, then resets the finished environments (from a fresh `reset` draw).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import sys
import warnings
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import struct

from catsac_jax import gym_tasks
from catsac_jax.algo.transition import Transition
from catsac_jax.config import GYM_BACKEND, ConfigError


def _import_brax_envs():
    """brax.envs, without MJX's optional warp backend unless the process asks for it.

    With warp-lang installed (MuJoCo Playground depends on it), importing MJX loads warp and
    builds mujoco_warp's kernels: ~3 s of CPU at every start, half of the trainer's imports.
    The env families here run MJX's JAX implementation, which MJX also picks on every device
    unless MJX_GPU_DEFAULT_WARP=true, so warp is kept out unless the process has imported it
    already or set that variable. MJX's notices on import (warp missing) are not ours to show.
    """
    keep_out = ("warp" not in sys.modules
                and os.environ.get("MJX_GPU_DEFAULT_WARP", "f").lower() != "true")
    if keep_out:
        sys.modules["warp"] = None  # `import warp` raises ImportError, which MJX handles
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from brax import envs
    finally:
        if keep_out:
            del sys.modules["warp"]  # a later `import warp` of the user's own works
    return envs


brax_envs = _import_brax_envs()

from catsac_jax.envs.anchors import AnchorReward  # noqa: E402 (imports brax: after the above)

BACKENDS = ("mjx", "generalized", "positional", "spring")
DMC_PREFIX = "dmc/"
GYM_PREFIX = gym_tasks.PREFIX


def names() -> list[str]:
    """Every environment brax.envs registers."""
    return sorted(brax_envs._envs)  # brax keeps its registry here; there is no public getter


def _playground():
    """mujoco_playground, or ConfigError saying how to install it."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import mujoco_playground
    except ImportError as err:
        raise ConfigError(f"dmc/ envs need MuJoCo Playground ({err}): pip install "
                          "'catsac_jax[dmc]', or make install") from None
    return mujoco_playground


def dmc_names() -> list[str]:
    """Every DeepMind Control Suite task as `env=` takes it (`dmc/CheetahRun`, ...)."""
    return sorted(DMC_PREFIX + n for n in _playground().dm_control_suite.ALL_ENVS)


def _check_dmc(task: str) -> None:
    pg = _playground()
    if task in pg.dm_control_suite.ALL_ENVS:
        return
    if task in pg.locomotion.ALL_ENVS or task in pg.manipulation.ALL_ENVS:
        raise ConfigError(f"env={DMC_PREFIX}{task}: Playground's locomotion and manipulation envs "
                          "need MuJoCo Menagerie robot assets, which Playground clones from "
                          "GitHub on first use (no package registry has them): not supported")
    raise ConfigError(f"env={DMC_PREFIX}{task} is not a DeepMind Control Suite task of MuJoCo "
                      f"Playground; choose one of: {', '.join(dmc_names())}")


def _one_line(err: BaseException) -> str:
    """An exception as `Type: first line` (stops.first_line's form; stops is a layer above)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def _factory(name: str):
    """The callable `module:attribute` names; ConfigError (one line) if there is none."""
    module_name, _, attribute = name.partition(":")
    if not module_name or not attribute:
        raise ConfigError(f"env={name}: a user env is module:callable, e.g. my_envs:make_env")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # ImportError, or anything the module raises on import
        raise ConfigError(f"env={name}: module {module_name} cannot be imported "
                          f"({_one_line(err)})") from None
    factory = getattr(module, attribute, None)
    if factory is None or not callable(factory):
        raise ConfigError(f"env={name}: module {module_name} has no callable {attribute}")
    return factory


def check(name: str, backend: str, reward: str = "dense") -> None:
    """ConfigError (one line) unless `name` names an env of one of the families (a user env's
    factory is found, not yet called) and `backend` and `reward` fit it."""
    if reward == "anchors" and (":" in name or name.startswith((DMC_PREFIX, GYM_PREFIX))):
        raise ConfigError(f"reward=anchors needs a brax.envs env (it reads Brax's body 0 as the "
                          f"torso): env={name} is not one")
    if name.startswith(GYM_PREFIX):
        # mjx: the default as given (and the record of runs from before gym/ runs recorded mujoco)
        if backend not in (GYM_BACKEND, "mjx"):
            raise ConfigError(f"backend={backend}: gym/ envs step Gymnasium's own MuJoCo (C, on "
                              "the host), which has no backends: leave backend= at its default")
        gym_tasks.task_id(name)
        return
    if backend not in BACKENDS:
        also = f" ({GYM_BACKEND}: gym/ envs only)" if backend == GYM_BACKEND else ""
        raise ConfigError(f"backend={backend} is not one of: {', '.join(BACKENDS)}{also}")
    if ":" in name:
        _factory(name)
    elif name.startswith(DMC_PREFIX):
        if backend != "mjx":
            raise ConfigError(f"backend={backend}: dmc/ envs run on MJX only (backend=mjx)")
        _check_dmc(name[len(DMC_PREFIX):])
    elif name not in brax_envs._envs:
        raise ConfigError(f"env={name} is not a Brax environment; choose one of: "
                          f"{', '.join(names())} (or dmc/<task>, gym/<id>, or module:callable)")


class _SizedEnv(brax_envs.Wrapper):
    """An env whose observation size is worked out once, from shapes: Brax's own property
    runs a whole reset each time it is read (eagerly outside a trace: ~40 s for ant/mjx on a
    slow CPU; traced again inside every program that reads it). Refuses (ConfigError) an env
    whose observation is not one flat vector."""

    def __init__(self, env, name: str):
        super().__init__(env)
        key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        try:
            obs = jax.eval_shape(env.reset, key).obs
        except Exception as err:  # a user env whose reset does not trace
            raise ConfigError(f"env={name}: its reset(key) failed ({_one_line(err)})") from None
        if isinstance(obs, Mapping) or getattr(obs, "ndim", 0) != 1:
            shape = ({k: tuple(v.shape) for k, v in obs.items()} if isinstance(obs, Mapping)
                     else getattr(obs, "shape", type(obs).__name__))
            raise ConfigError(f"env={name}: its observation is {shape}, not one flat vector "
                              "(dict and image observations are not supported)")
        self._observation_size = obs.shape[-1]

    @property
    def observation_size(self) -> int:
        return self._observation_size


@contextlib.contextmanager
def _brax_quiet():
    """Brax warns on every model load that it is no longer maintained: news to no one here,
    and two lines before the run's own output. Also when a user's factory builds a Brax env."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
        yield


def _user_env(name: str):
    try:
        with _brax_quiet():
            env = _factory(name)()
    except ConfigError:
        raise
    except Exception as err:  # whatever the user's function raises
        raise ConfigError(f"env={name}: calling it raised {_one_line(err)}") from None
    missing = [a for a in ("reset", "step", "action_size") if not hasattr(env, a)]
    if missing:
        raise ConfigError(f"env={name} returned a {type(env).__name__}, not a Brax or Playground "
                          f"env (it has no {', '.join(missing)})")
    return env


def make(name: str, backend: str, reward: str = "dense", anchor_interval: float = 1.0):
    """The env `name` names, unbatched and without its suite's training wrappers (whose
    auto-reset loses the true s' of a truncation), with the anchor task's reward if `reward`
    is anchors; only its observation size is read once, from shapes. ConfigError (one line)
    for a name or an object that is not a usable env."""
    check(name, backend, reward)
    if name.startswith(GYM_PREFIX):
        from catsac_jax.envs import gym as gym_envs  # imports Gymnasium: only for its family

        return gym_envs.GymEnv(name)
    if ":" in name:
        env = _user_env(name)
    elif name.startswith(DMC_PREFIX):
        pg = _playground()
        with contextlib.redirect_stdout(io.StringIO()):
            env = pg.dm_control_suite.load(name[len(DMC_PREFIX):], config_overrides={"impl": "jax"})
    else:
        with _brax_quiet():
            env = brax_envs.get_environment(name, backend=backend)
    if reward == "anchors":
        env = AnchorReward(env, anchor_interval)
    return _SizedEnv(env, name)


def from_config(cfg):
    """The env of a run's config (`env`, `backend`, `reward`, `anchor_interval`)."""
    return make(cfg.env, cfg.backend, cfg.reward, cfg.anchor_interval)


def physics(state):
    """The simulator state inside an env state: Brax's pipeline state, Playground's MJX data."""
    return state.pipeline_state if hasattr(state, "pipeline_state") else state.data


def mj_model(env):
    """The env's mujoco.MjModel (Brax keeps it in its System); ConfigError (one line) for an
    env without one (a pure-JAX env of one's own: nothing to draw)."""
    system = getattr(env, "sys", None)
    model = getattr(system, "mj_model", None) if system is not None else getattr(env, "mj_model", None)
    if model is None:
        inner = getattr(env, "unwrapped", env)
        raise ConfigError(f"this env ({type(inner).__name__}) has no MuJoCo model to draw: render "
                          "needs one (Brax's, Playground's and Gymnasium's envs have one); a "
                          "pure-JAX env is evaluated and plotted, not rendered")
    return model


def drawable(env) -> bool:
    """Whether render can draw the env (it has a MuJoCo model)."""
    try:
        mj_model(env)
    except Exception:  # ConfigError, or a user env's own error: either way nothing to draw
        return False
    return True


@struct.dataclass
class EnvState:
    """N environments of one seed."""

    brax: brax_envs.State  # batched [N]: the env's own state (Brax or Playground; the name is
    # kept for checkpoints written before Playground envs)
    steps: jnp.ndarray  # int32 [N]: steps taken in the current episode
    episode_return: jnp.ndarray  # float32 [N]: reward summed over the current episode


def _strong(tree):
    """Drop weak types (Brax resets return some) so the scan carry has one fixed type."""
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


def _obs(state: brax_envs.State) -> jnp.ndarray:
    return state.obs.astype(jnp.float32)


def _reset_brax(env: brax_envs.Env, keys: jax.Array) -> brax_envs.State:
    brax_state = _strong(jax.vmap(env.reset)(keys))
    return brax_state.replace(obs=_obs(brax_state))


def reset(env: brax_envs.Env, key: jax.Array, num_envs: int) -> EnvState:
    return EnvState(brax=_reset_brax(env, jax.random.split(key, num_envs)),
                    steps=jnp.zeros((num_envs,), jnp.int32),
                    episode_return=jnp.zeros((num_envs,), jnp.float32))


def _select(mask: jnp.ndarray, on_true, on_false):
    """Per-environment select over matching pytrees with leading axis N."""
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, on_true, on_false)


def finite_action(action: jnp.ndarray) -> jnp.ndarray:
    """`action` with its NaN/Inf entries as 0 (the others exactly as they are): an env never
    steps with a non-finite action. A run that on_divergence=continue trains on past its
    divergence (NaN parameters, NaN actions) keeps finite envs: a terminating one would
    otherwise end every episode at every step, and the reset branch would then run on every
    step for every run; MuJoCo (gym/) would reset and warn at each step."""
    return jnp.where(jnp.isfinite(action), action, jnp.zeros_like(action))


def step(env: brax_envs.Env, state: EnvState, action: jnp.ndarray, reset_keys: jax.Array,
         episode_length: int) -> tuple[EnvState, Transition, jnp.ndarray, jnp.ndarray]:
    """Step N envs with action [N, act_dim].

    Returns (next state, transitions [N], done [N], return of the episode that just ended [N]).
    An episode ends by termination (the env's `done`) or by truncation at `episode_length`
    steps; finished environment j restarts from a fresh reset drawn with `reset_keys[j]`.
    The resets are computed only on steps where some episode ended (call this outside any
    vmap, over all environments at once, so that the branch stays a real `lax.cond`); a
    host-stepped env (gym/) resets them inside its step's host call instead.
    """
    steps = state.steps + 1
    action = finite_action(action.astype(jnp.float32))
    host_stepped = hasattr(env, "step_and_reset")  # gym/: resets in the step's own host call
    if host_stepped:
        next_obs, reward, done_flag, brax_next = env.step_and_reset(
            state.brax, action, reset_keys, steps >= episode_length)
    else:
        stepped = _strong(jax.vmap(env.step)(state.brax, action))
        next_obs, reward, done_flag = _obs(stepped), stepped.reward, stepped.done
    terminated = done_flag > 0.5
    truncated = (steps >= episode_length) & ~terminated
    transition = Transition(
        obs=state.brax.obs, action=action, reward=reward.astype(jnp.float32), next_obs=next_obs,
        terminated=terminated, truncated=truncated,
    )
    episode_return = state.episode_return + transition.reward
    done = terminated | truncated
    if not host_stepped:
        stepped = stepped.replace(obs=next_obs)
        brax_next = jax.lax.cond(jnp.any(done),
                                 lambda: _select(done, _reset_brax(env, reset_keys), stepped),
                                 lambda: stepped)
    next_state = EnvState(
        brax=brax_next,
        steps=jnp.where(done, 0, steps),
        episode_return=jnp.where(done, 0.0, episode_return),
    )
    return next_state, transition, done, episode_return


def evaluate(env: brax_envs.Env, policy, keys: jax.Array, episodes: int,
             episode_length: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(returns [S, episodes], env steps taken) of S policies' deterministic episodes, all run
    in parallel: `policy(obs [S, episodes, obs_dim]) -> action [S, episodes, act_dim]`, keys
    [S, 2] (one per policy). Each episode runs up to `episode_length` steps and is counted
    until it terminates. The loop ends as soon as every episode has ended: evaluation takes
    ~10x the training's env steps (10 episodes per 1000 steps), and the steps after the last
    termination add nothing to any return. One loop over all S, not a vmapped loop per
    policy: that would step every policy until the slowest ends anyway, and select each
    step's results. The returns equal a fixed-length loop's up to float32 rounding (XLA
    compiles the two loops apart; experiments/results/mujoco/README.md)."""
    total, steps, _ = _episodes(env, lambda obs, _: policy(obs), keys, episodes, episode_length,
                                count_lengths=False)
    return total, steps


def evaluate_episodes(env: brax_envs.Env, policy, keys: jax.Array, episodes: int,
                      episode_length: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(returns [S, episodes], lengths [S, episodes] int32): `evaluate`'s episodes with each
    one's length (steps until it terminated, or `episode_length`), for `catsac_jax.evaluate`.
    `policy(obs, step)` also gets the step number, so that a sampling policy can fold it into
    its key."""
    total, _, lengths = _episodes(env, policy, keys, episodes, episode_length, count_lengths=True)
    return total, lengths


def record_episodes(env: brax_envs.Env, policy, keys: jax.Array, episodes: int,
                    episode_length: int) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Every state of S policies' episodes, for analyses that need more than the returns:
    (obs [T, S, episodes, obs_dim], alive [T, S, episodes], terminated [T, S, episodes]) over
    T = `episode_length` steps. `alive` says the state at step t belongs to its episode (it
    has not terminated before t); `terminated` that the step from it ended the episode by
    termination. `policy(obs [S, episodes, obs_dim], step) -> action`; keys [S, 2] start the
    episodes as `evaluate`'s do. All T steps run (a host-stepped env skips the ended
    episodes), so a state's step index is its time in the episode."""
    start = jax.vmap(lambda k: reset(env, k, episodes).brax)(keys)
    if hasattr(env, "step_active"):
        step_all = jax.vmap(jax.vmap(env.step_active))
    else:
        step_all = jax.vmap(jax.vmap(lambda s, a, _: env.step(s, a)))

    def one_step(carry, t):
        brax_state, alive = carry
        obs = _obs(brax_state)
        nxt = _strong(step_all(brax_state, policy(obs, t), alive))
        terminated = alive & (nxt.done > 0.5)
        return (nxt, alive & ~terminated), (obs, alive, terminated)

    alive = jnp.ones((keys.shape[0], episodes), jnp.bool_)
    _, (obs, alive, terminated) = jax.lax.scan(one_step, (start, alive),
                                               jnp.arange(episode_length, dtype=jnp.int32))
    return obs, alive, terminated


def _episodes(env, policy, keys, episodes: int, episode_length: int, count_lengths: bool):
    start = jax.vmap(lambda k: reset(env, k, episodes).brax)(keys)
    if hasattr(env, "step_active"):  # a host-stepped env skips the episodes that have ended
        step_all = jax.vmap(jax.vmap(env.step_active))
    else:
        step_all = jax.vmap(jax.vmap(lambda s, a, _: env.step(s, a)))

    def running(carry):
        steps, _, _, alive, _ = carry
        return (steps < episode_length) & jnp.any(alive)

    def one_step(carry):
        steps, brax_state, total, alive, lengths = carry
        nxt = _strong(step_all(brax_state, finite_action(policy(_obs(brax_state), steps)), alive))
        total = total + jnp.where(alive, nxt.reward, 0.0)
        if count_lengths:  # without it the trainer's evaluation program is unchanged
            lengths = lengths + alive.astype(jnp.int32)
        alive = alive & (nxt.done < 0.5)
        return steps + 1, nxt, total, alive, lengths

    shape = (keys.shape[0], episodes)
    lengths = jnp.zeros(shape, jnp.int32) if count_lengths else None
    init = (jnp.int32(0), start, jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.bool_), lengths)
    steps, _, total, _, lengths = jax.lax.while_loop(running, one_step, init)
    return total, steps, lengths
