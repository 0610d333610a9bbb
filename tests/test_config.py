import dataclasses

import pytest

from catsac_jax.algo import learner
from catsac_jax.config import Config, ConfigError, check_loop_sizes, field_help, resolve


def test_defaults_are_table_2():
    cfg = Config()
    assert (cfg.batch_size, cfg.buffer_size, cfg.lr, cfg.gamma, cfg.tau) == (
        256, 1_000_000, 3e-4, 0.99, 0.005)
    assert (cfg.hidden_size, cfg.hidden_layers, cfg.init_alpha) == (256, 2, 1.0)
    assert (cfg.curiosity_hidden_size, cfg.curiosity_layers, cfg.curiosity_features) == (256, 4, 128)
    assert (cfg.beta, cfg.margin, cfg.curiosity_batches) == (0.1, 10.0, 100)
    assert (cfg.eval_every, cfg.eval_episodes) == (1000, 10)


def test_every_field_is_documented():
    for name, (_, doc) in field_help().items():
        assert doc and "\n" not in doc, name


@pytest.mark.parametrize("overrides, temperature, curiosity", [
    (dict(algo="catsac"), "discrete", "xrnd"),
    (dict(algo="sac"), "global", "none"),
    (dict(algo="catsac", temperature="real"), "real", "xrnd"),
    (dict(algo="catsac", curiosity="rnd"), "discrete", "rnd"),
    (dict(algo="catsac", curiosity="icm", rev=True), "discrete", "icm"),
    (dict(algo="sac", bonus="rnd"), "global", "rnd"),
    (dict(algo="sac", bonus="icm", curiosity="icm"), "global", "icm"),
    (dict(algo="sac", curiosity="xrnd"), "global", "xrnd"),  # a diagnostic model beside SAC
])
def test_presets_resolve(overrides, temperature, curiosity):
    cfg = resolve(Config(**overrides))
    assert (cfg.temperature, cfg.curiosity) == (temperature, curiosity)
    assert resolve(cfg) == cfg  # idempotent


def test_sac_and_catsac_differ_only_in_temperature_and_curiosity():
    sac, cat = resolve(Config(algo="sac")), resolve(Config(algo="catsac"))
    differ = {f.name for f in dataclasses.fields(Config)
              if getattr(sac, f.name) != getattr(cat, f.name)}
    assert differ == {"algo", "temperature", "curiosity"}


@pytest.mark.parametrize("overrides, key", [
    (dict(algo="sac", rev=True), "rev"),
    (dict(algo="sac", temperature="real"), "temperature"),
    (dict(algo="sac", temperature="discrete"), "temperature"),
    (dict(algo="sac", bonus="rnd", curiosity="icm"), "curiosity"),
    (dict(algo="sac", level_scale=2.0), "level_scale"),
    (dict(algo="catsac", level_scale=0.0), "level_scale"),
    (dict(algo="sac", curiosity_obs_norm=True), "curiosity_obs_norm"),
    (dict(algo="catsac", bonus="rnd"), "bonus"),
    (dict(algo="catsac", temperature="global"), "temperature"),
    (dict(algo="catsac", curiosity="none"), "curiosity"),
    (dict(algo="ppo"), "algo"),
    (dict(curiosity="count"), "curiosity"),
    (dict(temperature="cold"), "temperature"),
    (dict(bonus="xrnd"), "bonus"),
    (dict(gamma=1.0), "gamma"),
    (dict(tau=0.0), "tau"),
    (dict(lr=0.0), "lr"),
    (dict(batch_size=0), "batch_size"),
    (dict(margin=-1.0), "margin"),
    (dict(beta=-0.1), "beta"),
    (dict(seeds=0), "seeds"),
    (dict(target_entropy=0.0), "target_entropy"),
])
def test_nonsense_is_a_one_line_error_naming_the_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        resolve(Config(**overrides))
    message = str(err.value)
    assert key in message and "\n" not in message


def test_spec_uses_minus_action_dim_by_default():
    spec = learner.LearnerSpec.from_config(Config(), obs_dim=27, act_dim=8)
    assert spec.target_entropy == -8.0 and spec.num_levels == 8
    assert spec.curiosity.hidden == (256,) * 4 and spec.hidden == (256, 256)
    spec = learner.LearnerSpec.from_config(Config(target_entropy=-2.5), obs_dim=27, act_dim=8)
    assert spec.num_levels == 3


@pytest.mark.parametrize("eval_every, checkpoint_every", [
    (1000, 10_000), (8192, 8192), (3000, 9000), (1024, 10_240), (50_000, 50_000)])
def test_checkpoint_every_defaults_to_the_multiple_of_eval_every_nearest_10k(eval_every,
                                                                             checkpoint_every):
    cfg = resolve(Config(eval_every=eval_every, total_steps=eval_every * 10))
    assert cfg.checkpoint_every == checkpoint_every
    check_loop_sizes(cfg)  # the default always fits


def test_an_explicit_checkpoint_every_is_kept_and_checked():
    assert resolve(Config(checkpoint_every=5000)).checkpoint_every == 5000
    with pytest.raises(ConfigError, match="checkpoint_every=10000 must be a multiple of "
                                          "eval_every=8192"):
        check_loop_sizes(resolve(Config(eval_every=8192, total_steps=8192 * 20,
                                        checkpoint_every=10_000)))


def test_checkpoint_every_takes_float_notation_like_every_integer_key():
    from catsac_jax.host import cli

    cfg, given = cli.parse_args(["checkpoint_every=2e4", "total_steps=1e5"])
    assert (cfg.checkpoint_every, cfg.total_steps) == (20_000, 100_000) and "checkpoint_every" in given


@pytest.mark.parametrize("total_steps", [2000, 5000])
def test_a_run_that_would_never_update_is_refused_naming_both_keys(total_steps):
    with pytest.raises(ConfigError, match=f"total_steps={total_steps} must be > "
                                          "learning_starts=5000: the run would end before it learns"):
        check_loop_sizes(resolve(Config(total_steps=total_steps)))
    check_loop_sizes(resolve(Config(total_steps=6000)))  # the first update at step 5000


def test_an_episode_longer_than_the_run_is_refused():
    with pytest.raises(ConfigError, match="episode_length=1000000000 exceeds total_steps=200000"):
        check_loop_sizes(resolve(Config(episode_length=10**9)))
    check_loop_sizes(resolve(Config(episode_length=200_000, eval_episodes=10)))


def test_the_work_of_one_evaluation_is_bounded():
    from catsac_jax.config import EVAL_STEPS_LIMIT

    at_bound = Config(episode_length=1000, eval_episodes=EVAL_STEPS_LIMIT // 1000)
    check_loop_sizes(resolve(at_bound))
    with pytest.raises(ConfigError, match=r"eval_episodes=10001 x episode_length=1000 = "
                                          r"10,001,000 env steps per evaluation and run, over "
                                          r"the bound of 10,000,000"):
        check_loop_sizes(resolve(dataclasses.replace(at_bound, eval_episodes=10_001)))


def test_the_key_reference_is_generated_from_the_config():
    """docs/config.md is `make docs`' output: a key added, renamed or redocumented in the
    Config without `make docs` fails here."""
    import os

    from catsac_jax.host import cli

    path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "docs", "config.md")
    with open(path) as fh:
        assert fh.read() == cli.reference(), "docs/config.md is stale: run make docs"
    for name in field_help():
        key = "sweep.<key>" if name == "sweep" else name
        assert f"| `{key}` |" in cli.reference()

