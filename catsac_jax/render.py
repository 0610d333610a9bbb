"""`python -m catsac_jax.render RUN_DIR [seed=0 steps=1000 format=html out=PATH]`: roll out the
deterministic policy of the latest checkpoint and write a viewer of the trajectory.

format=html: a single self-contained page (`catsac_jax.tools.viewer`: Brax's viewer, its libraries
inlined) to open in any browser, offline. format=gif: frames from MuJoCo's own offscreen
renderer (`mujoco.Renderer`; set MUJOCO_GL=egl or osmesa on a machine without a display).
Prints the episode return. For a sweep, the swept keys pick the grid point (e.g. beta=0.5).

Only the actor's parameters are read from the checkpoint (a partial restore): the replay
buffers are never loaded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from dataclasses import dataclass

import numpy as np

from catsac_jax import enable_compilation_cache, rundir
from catsac_jax.config import Config, ConfigError, members, value_text
from catsac_jax.tools.viewer import AssetsMissing

FORMATS = ("html", "gif")
GIF_MAX_FRAMES = 300  # longer rollouts are subsampled: a GIF for a README, not a video


@dataclass(frozen=True)
class Rollout:
    states: list  # per step, the simulator state (`envs.physics`: what a viewer draws)
    episode_return: float
    steps: int
    done: bool  # the episode terminated before `steps`


class RendererUnavailable(RuntimeError):
    """No OpenGL context for MuJoCo's renderer; the message says what to install."""


def _error(message: str) -> rundir.RunDirError:
    return rundir.RunDirError(message)


OPTIONS = ("seed", "steps", "format", "out")


def run_index(cfg: Config, seed: int, point: dict[str, float],
              options: tuple[str, ...] = ()) -> int:
    """Index of (grid point, seed) on the run axis of the checkpoint (`config.members`): every
    key swept over several values must be given. `options`: the calling tool's own."""
    index = rundir.chosen_runs(cfg, seed, point, options)
    for key, values in cfg.sweep.items():
        if key not in point and len(values) > 1:
            raise _error(f"{key} is swept in this run: give {key}=<one of "
                         f"{', '.join(value_text(v) for v in values)}>")
    return index[0]


def rollout(cfg: Config, params, steps: int, seed: int) -> Rollout:
    """One episode of the deterministic policy (tanh of the mean), at most `steps` long."""
    import jax

    from catsac_jax import envs
    from catsac_jax.algo import distributions
    from catsac_jax.algo.learner import LearnerSpec, networks

    env = envs.from_config(cfg)
    reset = jax.jit(env.reset)(jax.random.PRNGKey(seed))
    spec = LearnerSpec.from_config(cfg, env.observation_size, env.action_size)
    actor = networks(spec).actor

    def episode(params, state):
        def step(state, _):
            mean, _ = actor.apply(params, state.obs)
            nxt = env.step(state, distributions.mode(mean))
            return nxt, (envs.physics(nxt), nxt.reward, nxt.done)

        return jax.lax.scan(step, state, None, length=steps)[1]

    # params as an argument, not a constant: one compiled program (and cache entry) for
    # every seed, checkpoint and format
    pipeline, rewards, dones = jax.jit(episode)(params, reset)
    # On the host once, then sliced there: indexing device arrays leaf by leaf and step by
    # step would dispatch (and compile) thousands of tiny programs.
    first, pipeline, rewards, dones = jax.device_get((envs.physics(reset), pipeline, rewards, dones))
    dones = dones > 0
    length = int(np.argmax(dones)) + 1 if dones.any() else steps
    states = [first] + [jax.tree.map(lambda x, i=i: x[i], pipeline) for i in range(length)]
    return Rollout(states, float(rewards[:length].sum()), length, bool(dones.any()))


@dataclass(frozen=True)
class _Bodies:
    """What Brax's viewer reads of a state: `x`, the bodies' poses (world body left out)."""

    x: object


ELLIPSOID = 4  # mjtGeom.mjGEOM_ELLIPSOID: Brax's viewer has no shape for it
SPHERE = 2  # mjtGeom.mjGEOM_SPHERE


def _unit_sphere(rings: int = 12, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] on the unit sphere, triangles [F, 3] facing out): a UV sphere."""
    polar = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    azimuth = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    p, a = np.meshgrid(polar, azimuth, indexing="ij")
    ring = np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)], -1).reshape(-1, 3)
    vert = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    top, bottom = 0, len(vert) - 1
    at = lambda r, k: 1 + r * segments + k % segments  # noqa: E731
    faces = [(top, at(0, k), at(0, k + 1)) for k in range(segments)]
    for r in range(rings - 2):
        for k in range(segments):
            faces += [(at(r, k), at(r + 1, k), at(r + 1, k + 1)),
                      (at(r, k), at(r + 1, k + 1), at(r, k + 1))]
    faces += [(bottom, at(rings - 2, k + 1), at(rings - 2, k)) for k in range(segments)]
    return vert, np.asarray(faces, np.int64)


def scene_json(system, states) -> str:
    """Brax's viewer scene of `states`, with each ellipsoid geom (which Brax's viewer cannot
    draw) as a mesh: the unit sphere scaled by its three semi-axes, at the geom's pose."""
    from brax.io import json as brax_json

    types = np.asarray(system.geom_type)
    ellipsoids = np.flatnonzero(types == ELLIPSOID)
    if not ellipsoids.size:
        return brax_json.dumps(system, states)
    # Brax lists each body's geoms in geom order: dump the ellipsoids as spheres, then
    # replace each with its mesh at the same place.
    scene = json.loads(brax_json.dumps(
        system.replace(geom_type=np.where(types == ELLIPSOID, SPHERE, types)), states))
    bodies = np.asarray(system.geom_bodyid)
    links = [n or f"link {i}" for i, n in enumerate(system.link_names)] + ["world"]
    vert, face = _unit_sphere()
    for g in ellipsoids:
        same_body = np.flatnonzero(bodies == bodies[g])
        geom = scene["geoms"][links[bodies[g] - 1]][int(np.searchsorted(same_body, g))]
        geom.update(name="Mesh", vert=(vert * np.asarray(system.geom_size[g])).tolist(),
                    face=face.tolist())
    return json.dumps(scene)


def _drawn_model(model):
    """A copy of `model` for Brax's loader, which only draws it here: with MuJoCo's Newton
    solver, as Brax refuses others (Gymnasium's Humanoid uses PGS) although a pose needs none."""
    import copy

    import mujoco

    drawn = copy.copy(model)
    drawn.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    return drawn


def _set_data(env, state, data) -> None:
    """`data` posed and forward-computed from one stored state of any family."""
    import mujoco

    from catsac_jax import envs

    if hasattr(env, "set_data"):  # a Gymnasium task: MuJoCo's own state
        env.set_data(state, data)
        return
    # Brax's states name them q, qd; MJX data (Playground) qpos, qvel
    data.qpos[:] = np.asarray(state.q if hasattr(state, "q") else state.qpos)
    data.qvel[:] = np.asarray(state.qd if hasattr(state, "qd") else state.qvel)
    mujoco.mj_forward(envs.mj_model(env), data)


def _poses(env, states) -> list[tuple[np.ndarray, np.ndarray]]:
    """(xpos [nbody, 3], xquat [nbody, 4]) of every state, world body first."""
    if not hasattr(env, "set_data"):  # MJX data holds them
        return [(np.asarray(s.xpos), np.asarray(s.xquat)) for s in states]
    import mujoco

    from catsac_jax import envs

    data = mujoco.MjData(envs.mj_model(env))
    poses = []
    for state in states:
        _set_data(env, state, data)
        poses.append((data.xpos.copy(), data.xquat.copy()))
    return poses


def write_html(cfg: Config, states, path: str, title: str) -> None:
    from brax import base
    from brax.io import mjcf

    from catsac_jax import envs
    from catsac_jax.tools import viewer

    env = envs.from_config(cfg)
    system = getattr(env, "sys", None)
    if system is None:  # Playground's MJX data or a Gymnasium state: poses, not Brax's `x`
        try:
            with warnings.catch_warnings():  # brax warns on every load that it is unmaintained
                warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
                system = mjcf.load_model(_drawn_model(envs.mj_model(env)))
        except Exception as err:  # Brax's loader refuses some MJCF features
            raise RendererUnavailable(f"Brax's HTML viewer cannot load this model "
                                      f"({type(err).__name__}: {err}): use format=gif") from None
        states = [_Bodies(base.Transform(pos=pos[1:], rot=rot[1:]))
                  for pos, rot in _poses(env, states)]
    try:
        scene = scene_json(system, states)
    except KeyError as err:  # a geom type Brax's viewer has no entry for (an SDF)
        raise RendererUnavailable(f"Brax's HTML viewer cannot draw this model's geoms (type {err}): "
                                  "use format=gif") from None
    page = viewer.page(scene, title)
    _write(path, page.encode("utf-8"))


def gif_frames(cfg: Config, states, width: int = 480, height: int = 360) -> tuple[list, float]:
    """RGB frames [H, W, 3] uint8 from MuJoCo's renderer, and the seconds between them."""
    import mujoco

    from catsac_jax import envs

    env = envs.from_config(cfg)
    model = envs.mj_model(env)
    data = mujoco.MjData(model)
    every = max(1, -(-len(states) // GIF_MAX_FRAMES))
    frames = []
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as err:  # mujoco raises several types for a missing GL
        raise RendererUnavailable(
            f"MuJoCo's offscreen renderer could not start with MUJOCO_GL="
            f"{os.environ.get('MUJOCO_GL', '(unset)')} ({type(err).__name__}: {err}); install "
            "EGL (Debian: libegl1 libgl1-mesa-dri) or OSMesa (libosmesa6) and set MUJOCO_GL") from None
    with renderer:
        for state in states[::every]:
            _set_data(env, state, data)
            camera = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(model, camera)
            camera.lookat[:] = data.subtree_com[min(1, model.nbody - 1)]  # follow the torso
            renderer.update_scene(data, camera)
            frames.append(renderer.render().copy())
    return frames, float(env.dt) * every


def write_gif(cfg: Config, states, path: str) -> None:
    import io

    from PIL import Image

    frames, seconds = gif_frames(cfg, states)
    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(seconds * 1000))), loop=0)
    _write(path, buffer.getvalue())


def _write(path: str, content: bytes) -> None:
    """Never half a file under the final name (`rundir.write_atomically`)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    rundir.write_atomically(path, content)


def _parse(argv: list[str]):
    parser = argparse.ArgumentParser(prog="python -m catsac_jax.render",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("options", nargs="*", default=[], metavar="key=value",
                        help="seed=<k> (default: the run's first), steps=1000, format=html|gif, "
                        "out=PATH, and for a sweep the swept keys")
    args = parser.parse_args(argv)
    options, point = {}, {}
    for arg in args.options:
        key, sep, value = arg.partition("=")
        if not sep:
            raise _error(f"expected key=value, got {arg!r}")
        if key in ("seed", "steps"):
            try:
                options[key] = int(value)
            except ValueError:
                raise _error(f"{key}={value} is not an integer") from None
        elif key == "format":
            if value not in FORMATS:
                raise _error(f"format={value} is not one of: {', '.join(FORMATS)}")
            options[key] = value
        elif key == "out":
            options[key] = os.path.expanduser(value)
        else:
            try:
                point[key] = float(value)
            except ValueError:
                raise _error(f"unknown option {key!r} (seed, steps, format, out, or a swept key "
                             "with a number)") from None
    if options.get("steps", 1) < 1:
        raise _error(f"steps={options['steps']} must be >= 1")
    return rundir.user_path(args.run_dir), options, point


def main(argv: list[str] | None = None) -> int:
    try:
        run_dir, options, point = _parse(sys.argv[1:] if argv is None else argv)
        enable_compilation_cache()
        cfg = rundir.run_config(run_dir)
        seed = options.get("seed", cfg.seed)
        index = run_index(cfg, seed, point, OPTIONS)
        fmt = options.get("format", "html")
        if fmt != "html" and not os.environ.get("DISPLAY"):
            # Before mujoco is first imported (by brax): it picks its GL backend then.
            os.environ.setdefault("MUJOCO_GL", "egl")
        from catsac_jax import envs

        envs.mj_model(envs.from_config(cfg))  # something to draw, before anything runs
        if fmt == "html":
            from catsac_jax.tools import viewer

            viewer.check_assets()
        from catsac_jax.host.metrics_log import Phase
        from catsac_jax.rundir.checkpoints import load_actor

        step = rundir.latest_checkpoint(run_dir)
        if step is None:
            raise _error(f"{run_dir} has no complete checkpoint")
        chosen = "".join(f"_{k}{value_text(v)}" for k, v in members(cfg)[index][0].items())
        out = options.get("out") or os.path.join(run_dir, "render", f"seed{seed}{chosen}_step{step}.{fmt}")
        if os.path.isdir(out):
            raise _error(f"out={out} is a directory: name the file to write")
        # before the rollout
        rundir.check_writable(os.path.dirname(os.path.abspath(out)), f"out={out}", probe=True)
        params, step = load_actor(run_dir, index, step, cfg)
        with Phase("compiling and rolling out the policy", "rolled out"):
            result = rollout(cfg, params, options.get("steps", cfg.episode_length), seed)
        title = f"{cfg.env} {cfg.algo}, seed {seed}{chosen.replace('_', ' ')}, step {step}"
        try:
            if fmt == "html":
                write_html(cfg, result.states, out, title)
            else:
                write_gif(cfg, result.states, out)
        except OSError as err:
            raise rundir.cannot_create(f"out={out}", err, out) from None
    except (AssetsMissing, ConfigError) as err:  # RunDirError is a ConfigError
        print(f"error: {err}", file=sys.stderr)
        return 2
    except RendererUnavailable as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    ended = "terminated" if result.done else "time limit"
    print(f"episode return {result.episode_return:.2f} over {result.steps} steps ({ended}), "
          f"checkpoint step {step}; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
