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
