"""A trained policy outside the trainer: load it from a run directory in one call, or export it
to one self-contained file that jax and flax alone read back.

    from catsac_jax import policy
    act = policy.load("runs/hopper-catsac", seed=0)   # the final checkpoint's actor
    action = act(obs)                                  # obs [obs_dim] or [batch, obs_dim]

`act(obs)` is the deterministic action the trainer evaluates (tanh of the Gaussian mean);
`policy.load(..., deterministic=False)` samples instead, `act(obs, key)`. `policy.export(run_dir,
"hopper.policy")` writes the actor's parameters with its network sizes, precision, observation
and action sizes, env (with its backend and the run's time limit), algorithm, seed, grid point,
step and the exporting checkout's git commit;
`policy.load_exported("hopper.policy")` needs no run directory, no trainer config and no orbax.

`policy.export(run_dir, "hopper.onnx", format="onnx")` writes the deterministic actor as an ONNX
graph instead (for onnxruntime, a C++ controller, another framework; the `onnx` extra).

From the shell, `python -m catsac_jax.policy RUN_DIR [seed=k] [step=N] [<swept key>=v]
[format=policy|onnx] [out=DIR]` exports every chosen run (default: all of them, from the latest
checkpoint) to DIR/seed<k>[_<key><value>].policy (or .onnx; default DIR: RUN_DIR/policies).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from catsac_jax.algo import distributions
from catsac_jax.algo.networks import Actor
from catsac_jax.provenance import commit

FORMAT = "catsac_jax.policy/1"  # written into every exported file, checked on reading

Act = Callable[..., jax.Array]


def _act_function(params, hidden, act_dim: int, precision: str, deterministic: bool) -> Act:
    """The jitted `act(obs, key=None)` of an actor (parameters an argument of the program, not
    constants in it: one compiled program per input shape)."""
    actor = Actor(tuple(hidden), act_dim, precision)
    obs_dim = actor_sizes(params)[1]

    @jax.jit
    def action(params, obs, key):
        mean, log_std = actor.apply(params, obs)
        return distributions.mode(mean) if key is None else distributions.sample(key, mean, log_std)[0]

    params = jax.tree.map(jnp.asarray, params)

    def act(obs, key: jax.Array | None = None) -> jax.Array:
        if deterministic and key is not None:
            raise ValueError("this policy is deterministic: it takes no key (load it with "
                             "deterministic=False to sample)")
        if not deterministic and key is None:
            raise ValueError("a sampling policy (deterministic=False) needs act(obs, key)")
        obs = jnp.asarray(obs)
        if obs.ndim not in (1, 2) or obs.shape[-1] != obs_dim:
            raise ValueError(f"obs has shape {tuple(obs.shape)}: this policy takes [{obs_dim}] or "
                             f"[batch, {obs_dim}] (its env's observation size)")
        if obs.ndim == 1:  # as a batch of one: the same program, and the same bits, as batches
            return action(params, obs[None], key)[0]
        return action(params, obs, key)

    return act


def actor_sizes(params) -> tuple[list[int], int, int]:
    """(hidden widths, observation size, action size) from the actor's kernels."""
    layers = params["params"]["MLP_0"]
    kernels = [np.shape(layers[f"Dense_{i}"]["kernel"]) for i in range(len(layers))]
    return [k[1] for k in kernels[:-1]], kernels[0][0], kernels[-1][1] // 2


def _from_run(run_dir: str, seed: int | None, point: Mapping[str, float] | None,
              step: int | None) -> tuple[dict, dict]:
    """(the actor's parameters, what the export records of them) of one run of `run_dir`."""
    from catsac_jax import render, rundir
    from catsac_jax.config import default_episode_length
    from catsac_jax.rundir import checkpoints

    if os.path.isfile(run_dir):
        raise ValueError(f"{run_dir} is a file, not a run directory: policy.load_exported"
                         f"({run_dir!r}) reads a policy that policy.export wrote")
    cfg = rundir.run_config(run_dir)
    seed = cfg.seed if seed is None else seed
    index = render.run_index(cfg, seed, dict(point or {}))
    params, step = checkpoints.load_actor(run_dir, index, step, cfg)
    episode_length = cfg.episode_length or default_episode_length(cfg.env)
    return params, dict(env=cfg.env, backend=cfg.backend, episode_length=episode_length,
                        algo=cfg.algo, precision=cfg.precision, seed=seed, point=dict(point or {}),
                        step=step)


def load(run_dir: str, seed: int | None = None, point: Mapping[str, float] | None = None,
         step: int | None = None, deterministic: bool = True) -> Act:
    """The jitted `act(obs, key=None) -> action` of run `seed` (default: the run's first) and
    grid point `point` (e.g. {"beta": 0.5}; needed where the run swept a key) of `run_dir`,
    from its checkpoint at `step` (default: the latest)."""
    params, info = _from_run(os.path.expanduser(run_dir), seed, point, step)
    hidden, _, act_dim = actor_sizes(params)
    return _act_function(params, hidden, act_dim, info["precision"], deterministic)


FORMATS = ("policy", "onnx")  # export's file formats, also each file's suffix from the shell


def export(run_dir: str, path: str, seed: int | None = None,
           point: Mapping[str, float] | None = None, step: int | None = None,
           format: str = "policy") -> dict:
    """Write the actor of one run of `run_dir` (as `load` picks it) to the single file `path`;
    returns what the file records besides the parameters. `format="policy"`: the msgpack file
    `load_exported` reads; `format="onnx"`: the deterministic actor as an ONNX graph with the
    record in its metadata (catsac_jax.tools.onnx_actor; needs the `onnx` extra)."""
    if format not in FORMATS:
        raise ValueError(f"format={format} is not one of: {', '.join(FORMATS)}")
    params, info = _from_run(os.path.expanduser(run_dir), seed, point, step)
    hidden, obs_dim, act_dim = actor_sizes(params)
    info = dict(hidden=hidden, obs_dim=obs_dim, act_dim=act_dim, **info, commit=commit())
    if format == "onnx":
        from catsac_jax.tools import onnx_actor

        data = onnx_actor.serialized(params, info)
        info = dict(format="onnx", **info)
    else:
        info = dict(format=FORMAT, **info)
        data = serialization.msgpack_serialize({"info": info, "params": params})
    from catsac_jax import rundir

    rundir.write_atomically(os.path.expanduser(path), data, ".incomplete")
    return info


def read_exported(path: str) -> tuple[dict, dict]:
    """(what an exported file records, the actor's parameters)."""
    if os.path.isdir(os.path.expanduser(path)):
        raise ValueError(f"{path} is a directory, not an exported policy: policy.load({path!r}) "
                         "reads a run directory's")
    with open(os.path.expanduser(path), "rb") as fh:
        try:
            tree = serialization.msgpack_restore(fh.read())
        except Exception as err:  # msgpack raises several types for damaged bytes
            raise ValueError(f"{path} is not an exported catsac_jax policy ({type(err).__name__})") from None
    info = tree.get("info") if isinstance(tree, dict) else None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise ValueError(f"{path} is not an exported catsac_jax policy (format {FORMAT})")
    return info, tree["params"]


def load_exported(path: str, deterministic: bool = True) -> Act:
    """The jitted `act(obs, key=None) -> action` of a file `export` wrote."""
    info, params = read_exported(path)
    return _act_function(params, info["hidden"], info["act_dim"], info["precision"], deterministic)


def main(argv: list[str] | None = None) -> int:
    from catsac_jax import rundir
    from catsac_jax.config import ConfigError, members, run_names, runs_text, value_text
    from catsac_jax.rundir import checkpoints

    argv = sys.argv[1:] if argv is None else argv
    try:
        if not argv or argv[0].startswith("-"):
            raise ConfigError("usage: python -m catsac_jax.policy RUN_DIR [seed=k] [step=N] "
                              "[<swept key>=v] [format=policy|onnx] [out=DIR]")
        run_dir, options, point = rundir.user_path(argv[0]), {}, {}
        for arg in argv[1:]:
            key, sep, value = arg.partition("=")
            try:
                if not sep:
                    raise ConfigError(f"expected key=value, got {arg!r}")
                if key in ("seed", "step"):
                    options[key] = int(value)
                elif key == "format":
                    options[key] = value
                elif key == "out":
                    options[key] = rundir.user_path(value)
                else:
                    point[key] = float(value)
            except ValueError:
                raise ConfigError(f"{arg}: {key} takes a number (seed=, step=, or a swept key; "
                                  "format= and out= take a name)") from None
        file_format = options.get("format", "policy")
        if file_format not in FORMATS:
            raise ConfigError(f"format={file_format} is not one of: {', '.join(FORMATS)}")
        cfg = rundir.run_config(run_dir)
        if file_format == "onnx":
            from catsac_jax.tools import onnx_actor

            try:
                onnx_actor.require_onnx()
            except ImportError as err:
                raise ConfigError(str(err)) from None
        out = options.get("out") or os.path.join(run_dir, "policies")
        rundir.check_writable(out, f"out={out}", probe=True)
        os.makedirs(out, exist_ok=True)
        written, left_out = [], []
        step = options["step"] if "step" in options else rundir.latest_checkpoint(run_dir)  # one for all
        chosen_runs = rundir.chosen_runs(cfg, options.get("seed"), point,
                                         ("seed", "step", "format", "out"))
        for index in chosen_runs:
            chosen, seed = members(cfg)[index]
            name = f"seed{seed}" + "".join(f"_{k}{value_text(v)}" for k, v in chosen.items())
            path = os.path.join(out, f"{name}.{file_format}")
            try:
                info = export(run_dir, path, seed=seed, point=chosen, step=step, format=file_format)
            except checkpoints.NonFinitePolicy:
                if len(chosen_runs) == 1:
                    raise
                left_out.append(run_names(cfg)[index])  # the others are still worth having
                continue
            written.append(f"wrote {path} (step {info['step']})")
        if left_out and not written:
            raise checkpoints.nonfinite_policy(run_dir, left_out, step)
        if left_out:
            written.append(f"left out: {runs_text(left_out)} (trained on past its divergence, "
                           f"{rundir.DIVERGED_FILE}: not a policy to use)")
    except ConfigError as err:  # RunDirError is a ConfigError
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"error: out={out} cannot be written: {rundir.write_failure(err.filename or out, err)}",
              file=sys.stderr)
        return 2
    print("\n".join(written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
