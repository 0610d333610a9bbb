"""The typed run configuration: the one source of defaults (the paper's Table 2).

Every field is a command-line key (`key=value`). Fields marked "auto" are filled in by
`resolve` from `algo`, so `algo=catsac` and `algo=sac` differ only in the temperature and
curiosity settings. The resolved config is what a run records; the learner never reads
the config directly but a static `LearnerSpec` and traced `Hyper` values derived from it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

from catsac_jax.errors import ConfigError

ALGOS = ("sac", "catsac")
TEMPERATURES = ("global", "discrete", "real")
CURIOSITIES = ("none", "rnd", "xrnd", "icm")
BONUSES = ("none", "rnd", "icm")
CURIOSITY_CACHES = ("batch", "buffer")
REWARDS = ("dense", "anchors")  # the env's own reward, or the sparse anchor task (anchors.py)
DIVERGENCE_ACTIONS = ("stop", "continue")  # what a run does when one of its runs meets NaN/Inf
PRECISIONS = ("float32", "bfloat16")  # of the networks' matmuls (catsac_jax/precision.py)
# `curiosity_cache=auto` picks `buffer` while the filled part of the buffer stays below this
# many transitions: refreshing every stored state at each curiosity update then costs less,
# over the run, than scoring each update's batch (experiments/results/bench_update.md: the
# refresh overtakes batch scoring near 770K stored in float32 and 390K in bfloat16, and a run
# fills its buffer only gradually).
CACHE_AUTO_MAX_FILL = 750_000
AUTO = "auto"
# Checkpoints land on evaluation steps; by default every ~10K env steps.
CHECKPOINT_EVERY_NEAR = 10_000
# The most env steps one evaluation may take per run (eval_episodes x episode_length, stepped
# in parallel over the episodes): 1000x the paper's 10 x 1000. The memory check bounds what an
# evaluation holds; this bounds how long it may run (an env without termination steps every
# episode to its time limit).
EVAL_STEPS_LIMIT = 10_000_000
# Keys a sweep may grid over in one program: the learner's traced `Hyper` leaves. Every other
# key sets a shape, a branch or the env, so a grid over it needs separate runs.
SWEEPABLE = ("lr", "gamma", "tau", "beta", "margin", "bonus_scale")


def _doc(default, help_text: str, operational: bool = False):
    """A field with its one-line doc. `operational` marks a key that says where or how a run
    runs, not what it trains: a resume may change it (but run_dir), plot labels leave it out."""
    return field(default=default, metadata={"help": help_text, "operational": operational})


@dataclass(frozen=True)
class Config:
    """A CAT-SAC / SAC training run. Defaults are the paper's Table 2 unless noted."""

    # What to train.
    env: str = _doc("ant", "a brax.envs name, dmc/<task> (MuJoCo Playground's DeepMind Control "
                    "Suite), gym/<id> (Gymnasium's MuJoCo tasks, e.g. gym/Hopper-v5), or "
                    "module:callable (your own Brax or Playground env)")
    backend: str = _doc("mjx", "Brax physics backend: mjx, generalized, positional or spring; "
                        "gym/ envs record mujoco (Gymnasium's own MuJoCo, on the host)")
    reward: str = _doc("dense", "dense (the env's own) or anchors: +1 per anchor the torso passes, "
                       "its (x, z) appended to the observation (sparse; brax.envs envs, body 0 as the torso)")
    anchor_interval: float = _doc(1.0, "metres between anchors along x (reward=anchors); the "
                                  "ablation campaign's mild interval")
    algo: str = _doc("catsac", "sac (one global temperature) or catsac (curiosity-aware table)")
    temperature: str = _doc(
        AUTO, "auto, global, discrete or real (ablation: interpolated levels); auto follows algo"
    )
    curiosity: str = _doc(
        AUTO, "auto, none, rnd, xrnd or icm: the curiosity model; auto follows algo and bonus; "
        "with algo=sac and no bonus, a diagnostic model trained beside SAC that acts on nothing"
    )
    rev: bool = _doc(False, "ablation: subtract the curiosity level from the target entropy")
    level_scale: float = _doc(1.0, "not in the paper: lambda in h(s) = min(H~ + lambda k, H~ + K) "
                              "(rev: H~ - lambda k, same cap); 1 is the paper's")
    curiosity_obs_norm: bool = _doc(False, "not in the paper: the curiosity model sees "
                                    "observations standardised by their mean and std over the "
                                    "states of the last curiosity update, clipped to [-5, 5]")
    bonus: str = _doc("none", "baseline: none, rnd or icm intrinsic reward added to SAC (algo=sac)")
    # Seeds and budget.
    seed: int = _doc(0, "first seed; a K-seed run trains seeds seed..seed+K-1")
    seeds: int = _doc(1, "number of independent seeds trained in one vmapped program")
    devices: int = _doc(0, "devices the runs are split over; 0 = one per run up to all (on a CPU, "
                        "one device per core); runs that do not fill every device evenly are "
                        "padded with copies of the last run, whose results are dropped",
                        operational=True)
    total_steps: int = _doc(200_000, "environment steps per seed (the paper reports 200K)",
                            operational=True)
    num_envs: int = _doc(1, "vectorised environments per seed")
    updates_per_step: int = _doc(1, "gradient updates per loop step (one loop step = num_envs env steps)")
    episode_length: int | None = _doc(None, "time limit of an episode (truncation, not "
                                      "termination); empty means the env's own: Gymnasium's "
                                      "max_episode_steps for gym/, else 1000")
    learning_starts: int = _doc(5000, "env steps of uniform random actions before any update")
    # SAC (Table 2).
    batch_size: int = _doc(256, "minibatch size of every update")
    buffer_size: int = _doc(1_000_000, "replay buffer capacity in transitions, per seed")
    lr: float = _doc(3e-4, "Adam learning rate of every network and the temperature table")
    gamma: float = _doc(0.99, "discount factor")
    tau: float = _doc(0.005, "Polyak factor of the target critics, applied every update")
    hidden_size: int = _doc(256, "units per hidden layer of the actor and critics")
    hidden_layers: int = _doc(2, "hidden layers of the actor and critics")
    init_alpha: float = _doc(1.0, "initial temperature of every table entry")
    target_entropy: float | None = _doc(None, "base target entropy H~; empty means -|A|")
    precision: str = _doc("float32", "float32 (the paper's protocol) or bfloat16: every network's "
                          "matmul inputs in bfloat16, accumulated in float32; parameters, Adam "
                          "state, losses and statistics stay float32; auto: the run picks one "
                          "at its start and records it (float32 until a check finds bfloat16 "
                          "learning no worse)")
    # Curiosity (Table 2).
    beta: float = _doc(0.1, "X-RND importance weight of the hinge on synthesised states")
    margin: float = _doc(10.0, "X-RND curiosity margin m")
    curiosity_hidden_size: int = _doc(256, "units per hidden layer of the RND / ICM networks")
    curiosity_layers: int = _doc(4, "hidden layers of the RND / ICM networks")
    curiosity_features: int = _doc(128, "output features of the RND / ICM networks")
    curiosity_batches: int = _doc(100, "minibatch updates of the curiosity model per refresh")
    curiosity_update_every: int = _doc(1000, "env steps between curiosity updates (episode end)")
    bonus_scale: float = _doc(0.1, "eta: weight of the normalised intrinsic bonus (choice)")
    curiosity_cache: str = _doc(
        AUTO, "auto, batch (score each update batch) or buffer (store c per slot, refreshed at "
        "curiosity updates); same results, different cost")
    # Evaluation, outputs and resuming.
    eval_every: int = _doc(1000, "env steps between evaluations")
    eval_episodes: int = _doc(10, "deterministic-policy episodes per evaluation")
    checkpoint_every: int | None = _doc(
        None, "env steps between checkpoints (and one at the end); empty means the multiple of "
        f"eval_every nearest {CHECKPOINT_EVERY_NEAR}", operational=True)
    run_dir: str | None = _doc(None, "output directory; empty means runs/<env>-<algo>-<time>",
                               operational=True)
    resume: str | None = _doc(None, "run directory to continue from its latest checkpoint",
                              operational=True)
    memory_check: bool = _doc(True, "refuse to start a run whose estimated memory exceeds what is "
                              "available", operational=True)
    on_divergence: str = _doc("stop", "when a seed or grid point meets a non-finite value: stop "
                              "(all stop; the last checkpoint and metrics.csv intact) or continue "
                              "(diverged.json names it, its metrics are NaN from then on, the "
                              "others train on; all stop once none is left)", operational=True)
    wandb_project: str | None = _doc(None, "also send the metrics and the config to this Weights "
                                     "& Biases project (the wandb extra; WANDB_MODE=offline works)",
                                     operational=True)
    # Hyperparameter grids.
    sweep: dict[str, list[float]] = field(
        default_factory=dict, metadata={"help": "grid as sweep.<key>=v1,v2,... over "
                                        f"{', '.join(SWEEPABLE)}: grid x seeds run as one program"})


OPERATIONAL = tuple(f.name for f in dataclasses.fields(Config) if f.metadata.get("operational"))


def default_of(f: dataclasses.Field):
    """A Config field's default value (also for the ones built by a default_factory)."""
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def field_help() -> dict[str, tuple[object, str]]:
    """Each key's default and one-line doc, in declaration order (for `--help`)."""
    return {f.name: (default_of(f), f.metadata["help"]) for f in dataclasses.fields(Config)}


def value_text(value: float) -> str:
    """A swept value as names show it (labels, tags, file names): the shortest text that reads
    back as the same float, so distinct values never share a name."""
    return repr(float(value))


def grid(cfg: Config) -> list[dict[str, float]]:
    """The sweep's grid points in order (the last key varies fastest); [{}] without a sweep."""
    return [dict(zip(cfg.sweep, values, strict=True))
            for values in itertools.product(*cfg.sweep.values())]


def grid_points(cfg: Config) -> int:
    """len(grid(cfg)), counted without building the grid (a typo can make it astronomical)."""
    return math.prod(len(values) for values in cfg.sweep.values())


def runs(cfg: Config) -> int:
    """Independent trainings in the program: grid points x seeds."""
    return grid_points(cfg) * cfg.seeds


def members(cfg: Config) -> list[tuple[dict[str, float], int]]:
    """(grid point, seed) of every run, in the order of the program's run axis: run
    g * seeds + s is seed `seed + s` of grid point g. Every per-run list derives from this."""
    return [(point, cfg.seed + s) for point in grid(cfg) for s in range(cfg.seeds)]


def run_names(cfg: Config) -> list[str]:
    """One name per run, in run-axis order: the seed, after the grid point if swept."""
    return [", ".join([*(f"{k}={value_text(v)}" for k, v in point.items()), f"seed {seed}"])
            if point else str(seed) for point, seed in members(cfg)]


def runs_text(names: list[str]) -> str:
    """Runs (`run_names`' names) as messages name them: `seed(s) 1; 3`, or where grid points
    are named, `run(s) beta=0.5, seed 0; ...`."""
    kind = "seed(s)" if all(name.isdigit() for name in names) else "run(s)"
    return f"{kind} {'; '.join(names)}"


def at_point(cfg: Config, point: dict[str, float]) -> Config:
    """The config of one grid point: the swept keys set to its values, no sweep."""
    return dataclasses.replace(cfg, **point, sweep={})


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{name}={value} is not one of: {', '.join(allowed)}")


def default_checkpoint_every(eval_every: int) -> int:
    """The multiple of `eval_every` nearest CHECKPOINT_EVERY_NEAR (at least one)."""
    return max(1, round(CHECKPOINT_EVERY_NEAR / eval_every)) * eval_every


GYM_BACKEND = "mujoco"  # the backend a gym/ run records
DEFAULT_EPISODE_LENGTH = 1000  # Brax's and Playground's tasks, and the paper's


def default_episode_length(env: str) -> int:
    """The time limit an env has unless `episode_length=` says otherwise."""
    if env.startswith("gym/"):
        from catsac_jax import gym_tasks  # Gymnasium's registry only (no JAX)

        return gym_tasks.time_limit(env)
    return DEFAULT_EPISODE_LENGTH


def resolve(cfg: Config) -> Config:
    """Fill the `auto` fields from `algo` and `bonus` (and an empty episode_length from the
    env) and check the combination.

    Returns a new config; raises ConfigError naming the offending key(s).
    """
    for f in dataclasses.fields(cfg):  # config.yaml (OmegaConf) would read `${` as a reference
        value = getattr(cfg, f.name)
        if isinstance(value, str) and "${" in value:
            raise ConfigError(f"{f.name}={value}: '${{' cannot be part of a value (config.yaml "
                              "would read it as a reference to another key)")
    _choice("algo", cfg.algo, ALGOS)
    _choice("temperature", cfg.temperature, TEMPERATURES + (AUTO,))
    _choice("curiosity", cfg.curiosity, CURIOSITIES + (AUTO,))
    _choice("bonus", cfg.bonus, BONUSES)
    _choice("curiosity_cache", cfg.curiosity_cache, CURIOSITY_CACHES + (AUTO,))
    _choice("precision", cfg.precision, PRECISIONS + (AUTO,))  # auto: train._prepare_run picks
    _choice("reward", cfg.reward, REWARDS)
    _choice("on_divergence", cfg.on_divergence, DIVERGENCE_ACTIONS)
    if cfg.algo == "sac":
        if cfg.temperature not in (AUTO, "global"):
            raise ConfigError(
                f"temperature={cfg.temperature} needs algo=catsac (algo=sac has one global temperature)"
            )
        if cfg.rev:
            raise ConfigError("rev=true needs algo=catsac (algo=sac has no curiosity levels)")
        if cfg.level_scale != 1.0:
            raise ConfigError(f"level_scale={cfg.level_scale} needs algo=catsac (algo=sac has no "
                              "curiosity levels)")
        if cfg.bonus == "none":  # any model, or none; a model then only scores (diagnostics)
            curiosity = "none" if cfg.curiosity == AUTO else cfg.curiosity
        elif cfg.curiosity in (AUTO, cfg.bonus):
            curiosity = cfg.bonus
        else:
            raise ConfigError(f"curiosity={cfg.curiosity} does not fit algo=sac: bonus={cfg.bonus} "
                              f"uses {cfg.bonus}")
        temperature = "global"
    else:
        if cfg.bonus != "none":
            raise ConfigError(f"bonus={cfg.bonus} needs algo=sac (the intrinsic-reward baselines)")
        if cfg.temperature == "global":
            raise ConfigError("temperature=global with algo=catsac is plain SAC: use algo=sac")
        if cfg.curiosity == "none":
            raise ConfigError("curiosity=none with algo=catsac leaves no curiosity levels: use algo=sac")
        temperature = "discrete" if cfg.temperature == AUTO else cfg.temperature
        curiosity = "xrnd" if cfg.curiosity == AUTO else cfg.curiosity
    if cfg.curiosity_obs_norm and curiosity == "none":
        raise ConfigError("curiosity_obs_norm=true needs a curiosity model (algo=catsac, a "
                          "bonus, or curiosity=<model> with algo=sac)")
    cache = cfg.curiosity_cache
    if cache == AUTO:
        cache = "buffer" if min(cfg.buffer_size, cfg.total_steps) <= CACHE_AUTO_MAX_FILL else "batch"
    episode_length = cfg.episode_length
    if episode_length is None:
        episode_length = default_episode_length(cfg.env)
    checkpoint_every = cfg.checkpoint_every
    if checkpoint_every is None:  # eval_every < 1 is refused below, before this is read
        checkpoint_every = default_checkpoint_every(max(cfg.eval_every, 1))
    # What steps a gym/ env is Gymnasium's MuJoCo whatever backend= says (envs.check refuses
    # Brax's other backends there): the record says so.
    backend = GYM_BACKEND if cfg.env.startswith("gym/") and cfg.backend == "mjx" else cfg.backend
    resolved = dataclasses.replace(cfg, temperature=temperature, curiosity=curiosity,
                                   curiosity_cache=cache, checkpoint_every=checkpoint_every,
                                   episode_length=episode_length, backend=backend)
    _check_ranges(resolved)
    _check_sweep(resolved)
    return resolved


def check_loop_sizes(cfg: Config) -> None:
    """What a training run also needs (a learner alone does not): whole chunks, whole
    checkpoints, a first batch before the first update."""
    if cfg.eval_every % cfg.num_envs:
        raise ConfigError(f"eval_every={cfg.eval_every} must be a multiple of num_envs={cfg.num_envs}")
    if cfg.total_steps % cfg.eval_every:
        raise ConfigError(f"total_steps={cfg.total_steps} must be a multiple of eval_every={cfg.eval_every}")
    if cfg.checkpoint_every % cfg.eval_every:
        raise ConfigError(f"checkpoint_every={cfg.checkpoint_every} must be a multiple of "
                          f"eval_every={cfg.eval_every}")
    if cfg.total_steps <= cfg.learning_starts:
        raise ConfigError(f"total_steps={cfg.total_steps} must be > learning_starts="
                          f"{cfg.learning_starts}: the run would end before it learns (its first "
                          "learning_starts env steps take random actions)")
    if cfg.episode_length > cfg.total_steps:
        raise ConfigError(f"episode_length={cfg.episode_length} exceeds total_steps="
                          f"{cfg.total_steps}: no episode of the run would reach its time limit")
    if cfg.eval_episodes * cfg.episode_length > EVAL_STEPS_LIMIT:
        raise ConfigError(f"eval_episodes={cfg.eval_episodes} x episode_length="
                          f"{cfg.episode_length} = {cfg.eval_episodes * cfg.episode_length:,} env "
                          f"steps per evaluation and run, over the bound of {EVAL_STEPS_LIMIT:,}: "
                          "lower one of them")
    if cfg.learning_starts < cfg.batch_size:
        raise ConfigError(f"learning_starts={cfg.learning_starts} must be >= batch_size={cfg.batch_size}")
    if cfg.batch_size > cfg.buffer_size:
        raise ConfigError(f"batch_size={cfg.batch_size} exceeds buffer_size={cfg.buffer_size}")
    if cfg.num_envs > cfg.buffer_size:
        raise ConfigError(f"num_envs={cfg.num_envs} exceeds buffer_size={cfg.buffer_size}")


def _check_sweep(cfg: Config) -> None:
    uses = {"beta": (cfg.curiosity == "xrnd", "only X-RND (curiosity=xrnd) uses it"),
            "margin": (cfg.curiosity == "xrnd", "only X-RND (curiosity=xrnd) uses it"),
            "bonus_scale": (cfg.bonus != "none", "only the intrinsic bonus (bonus=rnd/icm) uses it")}
    for key, values in cfg.sweep.items():
        if key not in SWEEPABLE:
            raise ConfigError(f"sweep.{key} is not sweepable: {key} sets a shape, a branch or the "
                              f"env (separate runs needed); sweepable: {', '.join(SWEEPABLE)}")
        if not values:
            raise ConfigError(f"sweep.{key} has no values")
        if len(set(values)) != len(values):
            raise ConfigError(f"sweep.{key}={','.join(map(str, values))} repeats a value")
        used, why = uses.get(key, (True, ""))
        if not used:
            raise ConfigError(f"sweep.{key} has no effect in this run: {why}")
        for value in values:
            try:
                _check_ranges(dataclasses.replace(cfg, **{key: value}))
            except ConfigError as err:
                raise ConfigError(f"sweep.{key}: {err}") from None


def _check_ranges(cfg: Config) -> None:
    positive_ints = (
        "seeds", "total_steps", "num_envs", "updates_per_step", "episode_length", "batch_size",
        "buffer_size", "hidden_size", "hidden_layers", "curiosity_hidden_size",
        "curiosity_layers", "curiosity_features", "curiosity_batches",
        "curiosity_update_every", "eval_every", "eval_episodes", "checkpoint_every",
    )
    for name in positive_ints:
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name}={getattr(cfg, name)} must be a positive integer")
    for name in ("lr", "margin", "init_alpha", "anchor_interval", "level_scale"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name}={getattr(cfg, name)} must be > 0")
    for name in ("beta", "bonus_scale"):
        if not getattr(cfg, name) >= 0:
            raise ConfigError(f"{name}={getattr(cfg, name)} must be >= 0")
    if not 0 <= cfg.gamma < 1:
        raise ConfigError(f"gamma={cfg.gamma} must be in [0, 1)")
    if not 0 < cfg.tau <= 1:
        raise ConfigError(f"tau={cfg.tau} must be in (0, 1]")
    if cfg.devices < 0:
        raise ConfigError(f"devices={cfg.devices} must be >= 0 (0 = one per run up to all)")
    if cfg.learning_starts < 0:
        raise ConfigError(f"learning_starts={cfg.learning_starts} must be >= 0")
    if cfg.algo == "catsac" and cfg.target_entropy is not None and cfg.target_entropy == 0:
        raise ConfigError(
            f"target_entropy={cfg.target_entropy} leaves no curiosity levels with algo=catsac "
            "(K = ceil(|H~|) = 0)"
        )
