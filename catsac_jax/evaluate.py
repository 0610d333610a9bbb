"""`python -m catsac_jax.evaluate RUN_DIR [episodes=100 seed= step= env= deterministic=true
eval_seed= out=PATH]`: evaluate a run's policies on more episodes than the run did, on another
env whose sizes match, or with sampled actions, in one compiled program.

Every run of RUN_DIR is evaluated (every seed and grid point) unless `seed=` or a swept key
(e.g. `beta=0.5`) narrows them, all in one vmapped program over the runs, as the trainer
evaluates. The actor comes from the latest checkpoint unless `step=` names another kept one.
By default each run's episodes start from its own evaluation key at that step, the trainer's:
with `episodes=` the run's `eval_episodes` they are the very episodes of its evaluation at
that step (the same returns); `eval_seed=N` draws other episodes, the same for every run.
RUN_DIR may also be a file `policy.export` wrote (its env unless `env=`; keys from `eval_seed`,
default 0; the output beside it, named for it: <file>_step<step>_...json).

Prints per run the mean, std, median, min and max of the return and of the episode length, each
with a 95% bootstrap interval of its mean; writes them with every episode's return and length to
JSON (default RUN_DIR/eval/step<step>_<env>_<episodes>ep.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys

import numpy as np

from catsac_jax import enable_compilation_cache, rundir
from catsac_jax.config import (
    Config,
    ConfigError,
    default_episode_length,
    members,
    run_names,
    runs_text,
    value_text,
)

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # the interval is a pure function of the returns
SAMPLING_STREAM = 0x7FFFFFFF  # folded into an episode key for the key of a sampled action
INTEGER_OPTIONS = ("episodes", "seed", "step", "eval_seed")
OPTIONS = (*INTEGER_OPTIONS, "env", "deterministic", "out")


@dataclasses.dataclass(frozen=True)
class Policies:
    """The actors to evaluate, stacked over runs, and what the output says of them."""

    params: dict  # the actor's parameter tree, every leaf [runs, ...]
    names: list[dict]  # per run: {"seed": s, **grid point} (an exported file records both)
    eval_keys: np.ndarray | None  # [runs, 2] the trainer's evaluation keys, or None
    env: str  # trained on
    backend: str  # the trained env's
    precision: str
    step: int
    episode_length: int
    devices: int  # the trainer's device count for these runs (its program's shape)
    source: dict  # run_dir or policy file
    left_out: tuple[int, ...] = ()  # positions of runs evaluated but left out of the report


def _parse(argv: list[str]) -> tuple[str, dict, dict]:
    parser = argparse.ArgumentParser(prog="python -m catsac_jax.evaluate",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run directory, or a file policy.export wrote")
    parser.add_argument("options", nargs="*", default=[], metavar="key=value",
                        help="episodes=100, seed=<k> (default: every seed), step=<checkpoint>, "
                        "env=<name>, deterministic=true|false, eval_seed=<k>, out=PATH, and for "
                        "a sweep the swept keys (default: every grid point)")
    args = parser.parse_args(argv)
    options, point = {}, {}
    for arg in args.options:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ConfigError(f"expected key=value, got {arg!r}")
        if key in INTEGER_OPTIONS:
            try:
                options[key] = int(value)
            except ValueError:
                raise ConfigError(f"{key}={value} is not an integer") from None
        elif key == "deterministic":
            if value.lower() not in ("true", "false"):
                raise ConfigError(f"deterministic={value} is not true or false")
            options[key] = value.lower() == "true"
        elif key in ("env", "out"):
            options[key] = os.path.expanduser(value) if key == "out" else value
        else:
            try:
                point[key] = float(value)
            except ValueError:
                raise ConfigError(f"unknown option {key!r} (episodes, seed, step, env, deterministic, "
                                  "eval_seed, out, or a swept key with a number)") from None
    if options.get("episodes", 1) < 1:
        raise ConfigError(f"episodes={options['episodes']} must be >= 1")
    if options.get("out", "x").endswith(os.sep) or os.path.isdir(options.get("out", "")):
        raise ConfigError(f"out={options['out']} is a directory: name the file to write")
    return rundir.user_path(args.run_dir), options, point


def from_run_dir(run_dir: str, seed: int | None, point: dict, step: int | None) -> Policies:
    from catsac_jax.config import runs
    from catsac_jax.loop import sharding
    from catsac_jax.rundir import checkpoints

    cfg = rundir.run_config(run_dir)
    index = rundir.chosen_runs(cfg, seed, point, OPTIONS)
    leaves, step = checkpoints.load_leaves(run_dir, (checkpoints.ACTOR_PREFIX, "eval_key"), step)
    if "eval_key" not in leaves:
        raise rundir.RunDirError(f"the checkpoint at step {step} of {run_dir} has no eval_key")
    source = {"run_dir": run_dir}
    # Runs trained on past their divergence: evaluated with the others (the trainer's program
    # shape, so that the others' returns stay its own), left out of the report.
    left_out = checkpoints.unusable(run_dir, cfg, leaves, index, step)
    if len(left_out) == len(index):
        raise checkpoints.nonfinite_policy(run_dir, [run_names(cfg)[i] for i in index], step)
    if left_out:
        source["left_out"] = [run_names(cfg)[index[j]] for j in left_out]
    # All of a run's runs are evaluated in the trainer's program shape (its device count),
    # where this machine has as many devices.
    try:
        devices = sharding.device_count(cfg.devices if len(index) == runs(cfg) else 0, len(index))
    except ConfigError:
        devices = sharding.device_count(0, len(index))
    names = [{"seed": s, **p} for p, s in (members(cfg)[i] for i in index)]
    return Policies(checkpoints.actor_params(leaves, np.asarray(index)), names,
                    leaves["eval_key"][np.asarray(index)], cfg.env, cfg.backend, cfg.precision, step,
                    cfg.episode_length or default_episode_length(cfg.env), devices, source,
                    tuple(left_out))


def from_file(path: str) -> Policies:
    return from_files([path])


def from_files(paths: list[str]) -> Policies:
    """Exported policies of one env, network and precision, stacked to run as one program
    (one device per policy up to all of them)."""
    from catsac_jax import policy
    from catsac_jax.loop import sharding

    infos, trees = [], []
    for path in paths:
        try:
            info, params = policy.read_exported(path)
        except (OSError, ValueError) as err:
            raise ConfigError(str(err) if isinstance(err, ValueError) else
                              f"{path} cannot be read ({err.strerror or err})") from None
        infos.append(info)
        trees.append(params["params"])
    shared = ("env", "backend", "episode_length", "hidden", "obs_dim", "act_dim", "precision")
    for path, info in zip(paths[1:], infos[1:], strict=True):
        differs = [k for k in shared if info.get(k) != infos[0].get(k)]
        if differs:
            raise ConfigError(f"{path} differs from {paths[0]} in {differs[0]}: only policies of "
                              "one env, network and precision run together")
    stacked = {"params": _tree_map(lambda *leaves: np.stack([np.asarray(x) for x in leaves]), *trees)}
    names = [{"seed": i["seed"], **i["point"]} for i in infos]
    first = infos[0]
    # files exported before they recorded the backend and time limit get the defaults
    return Policies(stacked, names, None, first["env"], first.get("backend", Config().backend),
                    first["precision"], first["step"],
                    first.get("episode_length") or default_episode_length(first["env"]),
                    sharding.device_count(0, len(paths)),
                    {"policy_file": paths[0]} if len(paths) == 1 else {"policy_files": list(paths)})


def _tree_map(fn, tree, *more):
    """`fn` over the leaves of nested dicts of the same structure."""
    out = {}
    for key, value in tree.items():
        others = [m[key] for m in more]
        out[key] = _tree_map(fn, value, *others) if isinstance(value, dict) else fn(value, *others)
    return out


def evaluation_program(env, policies: Policies, deterministic: bool, episodes: int,
                       episode_length: int, devices: int):
    """The jitted (params [R], episode keys [R, 2]) -> (returns, lengths) [R, episodes]: each
    device runs its block of runs, as the trainer's evaluation does."""
    import jax

    from catsac_jax import envs, policy
    from catsac_jax.algo import distributions
    from catsac_jax.algo.networks import Actor
    from catsac_jax.loop import sharding

    hidden, _, act_dim = policy.actor_sizes(_tree_map(lambda x: x[0], policies.params))
    actor = Actor(tuple(hidden), act_dim, policies.precision)

    def block(params, keys):
        def act(obs, step):  # obs [runs, episodes, obs_dim]
            mean, log_std = jax.vmap(actor.apply)(params, obs)
            if deterministic:
                return distributions.mode(mean)
            step_keys = jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(
                k, SAMPLING_STREAM), step))(keys)
            return jax.vmap(lambda k, m, s: distributions.sample(k, m, s)[0])(step_keys, mean, log_std)

        return envs.evaluate_episodes(env, act, keys, episodes, episode_length)

    mesh = sharding.seed_mesh(devices)
    return jax.jit(sharding.over_seeds(block, mesh, in_specs=(sharding.PER_SEED,) * 2,
                                       out_specs=(sharding.PER_SEED,) * 2))


def bootstrap_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (fixed resampling seed)."""
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = rng.choice(values, size=(BOOTSTRAP_RESAMPLES, len(values))).mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def statistics(values: np.ndarray) -> dict:
    """Mean (of returns as the trainer's metrics.csv computes it, in float32), std, median, min,
    max."""
    return {"mean": float(np.mean(values)), "std": float(np.std(values)),
            "median": float(np.median(values)), "min": float(np.min(values)),
            "max": float(np.max(values))}


def run_results(names: list[dict], returns: np.ndarray, lengths: np.ndarray) -> list[dict]:
    out = []
    for name, ret, length in zip(names, returns, lengths, strict=True):
        ret_stats, length_stats = statistics(ret), statistics(length)
        ret_stats["ci95"] = list(bootstrap_interval(ret.astype(np.float64)))
        length_stats["ci95"] = list(bootstrap_interval(length.astype(np.float64)))
        out.append({**name, "return": ret_stats, "length": length_stats,
                    "returns": [float(r) for r in ret], "lengths": [int(n) for n in length]})
    return out


def output_name(policies: Policies, options: dict, point: dict) -> str:
    """The default output's file name: what was evaluated, so that evaluations do not overwrite
    one another (step120000_gym-Hopper-v5_100ep.json, ..._100ep_seed2_beta0.5.json)."""
    env = options.get("env", policies.env).replace("/", "-").replace(":", "-")
    name = f"step{policies.step}_{env}_{options.get('episodes', 100)}ep"
    if options.get("seed") is not None:
        name += f"_seed{options['seed']}"
    name += "".join(f"_{k}{value_text(v)}" for k, v in sorted(point.items()))
    if not options.get("deterministic", True):
        name += "_sampled"
    if options.get("eval_seed") is not None:
        name += f"_evalseed{options['eval_seed']}"
    return name + ".json"


def main(argv: list[str] | None = None) -> int:
    try:
        path, options, point = _parse(sys.argv[1:] if argv is None else argv)
        from catsac_jax.loop import sharding

        sharding.one_cpu_device_per_core()  # the trainer's devices, before JAX's backends start
        is_file = os.path.isfile(path)
        if is_file and ({"seed", "step"} & set(options) or point):
            raise ConfigError("an exported policy file holds one policy: seed=, step= and swept "
                              "keys apply to a run directory")
        if not is_file and not os.path.isdir(path):
            raise rundir.RunDirError(f"{path} does not exist")
        enable_compilation_cache()
        policies = from_file(path) if is_file else from_run_dir(
            path, options.get("seed"), point, options.get("step"))
        if is_file:  # beside the file, named for it too (a folder of policies evaluated in turn)
            where = os.path.dirname(path) or "."
            name = os.path.splitext(os.path.basename(path))[0] + "_" + output_name(policies, options, point)
        else:
            where, name = path, output_name(policies, options, point)
        out = options.get("out") or os.path.join(where, "eval", name)
        # before the episodes
        rundir.check_writable(os.path.dirname(os.path.abspath(out)), f"out={out}", probe=True)
        report = evaluate(policies, options)
        write_json(out, report)
    except ConfigError as err:  # RunDirError is a ConfigError
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stopped: nothing written", file=sys.stderr)
        return 130
    kind = "deterministic" if report["deterministic"] else "sampled-action"
    print(f"{report['env']}, step {report['step']}: {report['episodes']} {kind} episode(s) a "
          f"policy, starting from {report['keys']}")
    for run in report["runs"]:
        r, n = run["return"], run["length"]
        name = ", ".join(f"{k}={value_text(v)}" if k != "seed" else f"seed {v}" for k, v in run.items()
                         if k not in ("return", "length", "returns", "lengths"))
        print(f"{name}: return {r['mean']:.2f} +- {r['std']:.2f} (95% interval of the mean "
              f"{r['ci95'][0]:.2f} to {r['ci95'][1]:.2f}; median {r['median']:.2f}, min "
              f"{r['min']:.2f}, max {r['max']:.2f}); length {n['mean']:.1f} +- {n['std']:.1f} "
              f"({n['ci95'][0]:.1f} to {n['ci95'][1]:.1f}; median {n['median']:.0f}, min "
              f"{n['min']:.0f}, max {n['max']:.0f})")
    if report.get("left_out"):
        print(f"left out: {runs_text(report['left_out'])} (trained on past its divergence, "
              f"{rundir.DIVERGED_FILE}: not a policy to use)")
    print(f"wrote {out}")
    return 0


def evaluate(policies: Policies, options: dict) -> dict:
    """Run the evaluation `options` ask for (episodes, env, deterministic, eval_seed); the
    report `main` writes."""
    import jax

    from catsac_jax import envs, policy
    from catsac_jax.host.metrics_log import Phase
    from catsac_jax.loop import sharding

    env_name = options.get("env", policies.env)
    same = env_name == policies.env  # another env gets its own time limit and backend
    episode_length = policies.episode_length if same else default_episode_length(env_name)
    env = envs.make(env_name, policies.backend if same else Config().backend)
    _, obs_dim, act_dim = policy.actor_sizes(_tree_map(lambda x: x[0], policies.params))
    if (env.observation_size, env.action_size) != (obs_dim, act_dim):
        raise ConfigError(f"env={env_name} has {env.observation_size} observations and "
                          f"{env.action_size} actions, the policy (trained on {policies.env}) "
                          f"{obs_dim} and {act_dim}: the sizes differ")
    episodes = options.get("episodes", 100)
    deterministic = options.get("deterministic", True)
    runs = len(policies.names)
    if options.get("eval_seed") is not None or policies.eval_keys is None:
        seed = options.get("eval_seed") or 0
        keys = np.tile(np.asarray(jax.random.PRNGKey(seed)), (runs, 1))
        described = f"eval_seed {seed}: the same episodes for every run"
        if policies.eval_keys is None and options.get("eval_seed") is None:
            described += (" (an exported file keeps no evaluation key: the run directory's "
                          "own evaluation replays the trainer's episodes)")
    else:
        keys = np.asarray(jax.vmap(lambda k: jax.random.fold_in(k, policies.step))(
            policies.eval_keys))
        described = f"each run's evaluation key at step {policies.step}, as the trainer's"
    devices = policies.devices
    padded = sharding.padded_runs(runs, devices)
    pad = np.minimum(np.arange(padded), runs - 1)  # copies of the last run fill the devices
    program = evaluation_program(env, policies, deterministic, episodes, episode_length, devices)
    with Phase(f"compiling and running {episodes} episode(s) of {runs} run(s) on {env_name}",
               "evaluated"):
        returns, lengths = jax.device_get(program(
            _tree_map(lambda x: x[pad], policies.params), keys[pad]))
    return {**policies.source, "env": env_name, "trained_on": policies.env, "step": policies.step,
            "episodes": episodes, "episode_length": episode_length, "deterministic": deterministic,
            "keys": described, "commit": policy.commit(),
            "runs": [r for j, r in enumerate(run_results(policies.names, returns[:runs], lengths[:runs]))
                     if j not in policies.left_out]}


def write_json(path: str, report: dict) -> None:
    """Atomically: a failed write leaves no file under the name (nor a previous one changed)."""
    directory = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(directory, exist_ok=True)
        text = json.dumps(report, indent=1)
        # each list of numbers on one line (the episodes' returns and lengths)
        text = re.sub(r"\[\s+([-+.,\deE\s]+?)\s+\]", lambda m: f"[{' '.join(m.group(1).split())}]", text)
        rundir.write_atomically(path, text + "\n", ".incomplete")
    except OSError as err:
        raise rundir.cannot_create(f"out={path}", err, path) from None


if __name__ == "__main__":
    sys.exit(main())
