"""Which Gymnasium tasks `env=gym/<id>` takes, and their time limits: Gymnasium's registry
only, without JAX or MuJoCo, so that `config.resolve` and the command line's early refusals
can ask (the env itself is `gym_envs`).

Only Gymnasium's own MuJoCo tasks (`gymnasium.envs.mujoco`, v4 and v5) qualify: their whole
state is MuJoCo's, which the compiled loop carries and sets back exactly on every step. Other
Gymnasium envs keep state MuJoCo does not hold (Box2D's world, CartPole's Python attributes).
"""

from __future__ import annotations

import difflib

from catsac_jax.errors import ConfigError

PREFIX = "gym/"
_MUJOCO_ENTRY = "gymnasium.envs.mujoco."


def _registry():
    try:
        from gymnasium.envs.registration import registry
    except ImportError as err:
        raise ConfigError(f"gym/ envs need Gymnasium ({err}): pip install 'catsac_jax[gym]', "
                          "or make install") from None
    return registry


def _is_mujoco(spec) -> bool:
    return isinstance(spec.entry_point, str) and spec.entry_point.startswith(_MUJOCO_ENTRY)


def mujoco_ids() -> list[str]:
    """Every Gymnasium MuJoCo task id `env=gym/<id>` takes (`Hopper-v5`, ...), sorted."""
    return sorted(gym_id for gym_id, spec in _registry().items() if _is_mujoco(spec))


def names() -> list[str]:
    """The same as `env=` takes them (`gym/Hopper-v5`, ...)."""
    return [PREFIX + gym_id for gym_id in mujoco_ids()]


def task_id(name: str) -> str:
    """The Gymnasium id of `gym/<id>`; ConfigError (one line) unless it is a supported task."""
    gym_id = name[len(PREFIX):]
    registry = _registry()
    spec = registry.get(gym_id)
    if spec is not None and _is_mujoco(spec):
        return gym_id
    ids = mujoco_ids()
    if spec is None:
        close = difflib.get_close_matches(gym_id, ids, n=3, cutoff=0.5)
        hint = f"did you mean {', '.join(PREFIX + c for c in close)}? " if close else ""
        raise ConfigError(f"env={name}: Gymnasium has no env {gym_id}; {hint}gym/ takes its "
                          f"MuJoCo tasks: {', '.join(ids)}")
    family = gym_id.split("-v")[0]
    newest = [i for i in ids if i.split("-v")[0] == family]
    if newest:  # a v2/v3 id: Gym's old mujoco-py bindings
        raise ConfigError(f"env={name} needs mujoco-py (Gym's old MuJoCo bindings): use "
                          f"{PREFIX}{newest[-1]}")
    raise ConfigError(f"env={name} is not one of Gymnasium's MuJoCo tasks, whose whole state "
                      "MuJoCo holds and the compiled loop can set back; gym/ takes: "
                      f"{', '.join(ids)}")


def time_limit(name: str) -> int:
    """Gymnasium's `max_episode_steps` of the task (its truncation): 1000 for locomotion."""
    return int(_registry()[task_id(name)].max_episode_steps)
