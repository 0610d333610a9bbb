"""Factories for the user-env tests (`env=tests.user_envs:<name>`)."""

from brax import envs


def make_fast():
    """Brax's cheap test env, as a user would hand us their own."""
    return envs.get_environment("fast")


def make_not_an_env():
    return {"reset": None}


class DictObs(envs.Wrapper):
    def reset(self, rng):
        state = self.env.reset(rng)
        return state.replace(obs={"state": state.obs})


def make_dict_obs():
    return DictObs(envs.get_environment("fast"))


def make_pendulum_dict_obs():
    """A Brax MJCF env (its load warns that Brax is unmaintained) that is then refused."""
    return DictObs(envs.get_environment("inverted_pendulum"))


def make_raises():
    raise RuntimeError("no simulator here")


def make_falling_point():
    """A pure-JAX env whose episodes end at their own steps (tests.helpers.FallingPoint), its
    reward a float of the state (1 - x^2 / 2 per step alive), so that a return holds the
    bits of the whole trajectory."""
    from tests.helpers import FallingPoint

    class ShapedFallingPoint(FallingPoint):
        def step(self, state, action):
            nxt = super().step(state, action)
            return nxt.replace(reward=1.0 - 0.5 * nxt.obs[0] ** 2)

    return ShapedFallingPoint()
