"""`python -m catsac_jax.render`: the policy of the latest checkpoint as a self-contained HTML
viewer (checked in headless Chromium) and as a GIF from MuJoCo's renderer."""

import json
import os
import re
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
from PIL import Image

from catsac_jax import render, rundir, train
from catsac_jax.config import resolve
from catsac_jax.rundir import checkpoints
from catsac_jax.tools import viewer
from tests.helpers import REPO, SWEPT_BETAS, TINY, cli_env, tiny_config

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--virtual-time-budget=10000"]
STEPS = 30


def render_cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "catsac_jax.render", *args], capture_output=True,
                          text=True, cwd=cwd, env=cli_env(), timeout=600)


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    """A short SAC run on inverted_pendulum (Brax's `fast` env has no bodies to draw)."""
    run_dir = tmp_path_factory.mktemp("render") / "run"
    cfg = tiny_config(env="inverted_pendulum", algo="sac", seeds=2, total_steps=200,
                      learning_starts=100, eval_every=100, checkpoint_every=200, episode_length=50,
                      eval_episodes=1, buffer_size=1000, run_dir=str(run_dir))
    return train.run(cfg, progress=False)


def test_partial_restore_reads_the_final_actor_of_the_chosen_seed(pendulum_run):
    params, step = checkpoints.load_actor(pendulum_run.run_dir, 1)
    assert step == 200
    expected = jax.device_get(pendulum_run.state.learner.actor.params)
    leaves = jax.tree.leaves(params)
    assert len(leaves) == len(jax.tree.leaves(expected))
    for got, want in zip(leaves, jax.tree.leaves(jax.tree.map(lambda x: x[1], expected)), strict=True):
        np.testing.assert_array_equal(got, want)


def test_rollout_return_is_the_sum_of_a_hand_stepped_episode(pendulum_run):
    from catsac_jax import envs
    from catsac_jax.algo import distributions
    from catsac_jax.algo.learner import LearnerSpec, networks

    cfg = pendulum_run.config
    params, _ = checkpoints.load_actor(pendulum_run.run_dir, 0)
    result = render.rollout(cfg, params, 5, seed=0)
    env = envs.make(cfg.env, cfg.backend)
    state, total = jax.jit(env.reset)(jax.random.PRNGKey(0)), 0.0
    actor = networks(LearnerSpec.from_config(cfg, state.obs.shape[-1], env.action_size)).actor
    step = jax.jit(env.step)
    for _ in range(5):
        state = step(state, distributions.mode(actor.apply(params, state.obs)[0]))
        total += float(state.reward)
    assert result.steps == len(result.states) - 1 == 5
    np.testing.assert_allclose(result.episode_return, total, rtol=1e-5)


@pytest.fixture(scope="module")
def html_page(pendulum_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("html") / "viewer.html"
    proc = render_cli(pendulum_run.run_dir, "seed=1", f"steps={STEPS}", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"episode return -?[\d.]+ over \d+ steps", proc.stdout), proc.stdout
    return out


def test_html_needs_nothing_from_the_network(html_page):
    text = html_page.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)
    importmap = re.search(r'<script type="importmap">(.*?)</script>', text, re.S).group(1)
    assert "http" not in importmap and importmap.count('"data:text/javascript;base64,') == 7
    assert "unpkg.com" not in text and "cdn.jsdelivr" not in text


def _chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("headless Chromium is needed: `make system-deps` installs Debian's chromium")
    return exe


def test_html_renders_in_headless_chromium(html_page, tmp_path):
    exe = _chromium()
    url = html_page.resolve().as_uri()
    dom = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile1'}",
                          "--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
    html_tag = re.search(r"<html[^>]*>", dom).group(0)
    assert "data-error" not in html_tag, html_tag  # no uncaught error or rejected promise
    assert re.search(r'<body[^>]*data-viewer="ready"', dom)
    assert re.search(r'<canvas[^>]*data-engine="three.js', dom)

    shot = tmp_path / "shot.png"
    subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile2'}",
                    "--window-size=800,600", f"--screenshot={shot}", url],
                   capture_output=True, timeout=120, check=True)
    pixels = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3)
    background = np.median(pixels, axis=0)
    drawn = np.mean(np.abs(pixels - background).sum(axis=1) > 30)
    assert 0.001 < drawn < 0.5, drawn  # the pendulum and the GUI bar, on a plain background


def test_gif_from_mujoco_renderer(pendulum_run, tmp_path):
    out = tmp_path / "episode.gif"
    proc = render_cli(pendulum_run.run_dir, f"steps={STEPS}", "format=gif", f"out={out}")
    assert proc.returncode == 0, proc.stderr
    steps = int(re.search(r"over (\d+) steps", proc.stdout).group(1))
    gif = Image.open(out)
    # one frame per state (Pillow merges identical consecutive ones)
    assert gif.size == (480, 360) and 1 < gif.n_frames <= steps + 1
    frames = []
    for i in (0, gif.n_frames - 1):
        gif.seek(i)
        frames.append(np.asarray(gif.convert("RGB"), dtype=np.int16))
    assert all(f.std() > 5 for f in frames)  # something drawn
    assert np.abs(frames[0] - frames[1]).mean() > 0.01  # and it moves


def test_default_output_path_and_bad_options(pendulum_run, tmp_path):
    run_dir = pendulum_run.run_dir
    cases = [(["seed=7"], "seed=7 is not in this run (seeds 0..1)"),
             (["format=mp4"], "format=mp4 is not one of: html, gif"),
             (["beta=0.5"], "beta is not swept in this run"),
             (["steps=0"], "steps=0 must be >= 1"),
             (["colour=red"], "unknown option 'colour'")]
    for args, message in cases:
        proc = render_cli(run_dir, *args)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and message in lines[0], (args, proc.stderr)
    proc = render_cli(str(tmp_path))
    assert proc.returncode == 2 and "has no config.yaml" in proc.stderr
    assert not os.path.exists(os.path.join(run_dir, "render"))  # nothing written by bad calls


def test_paths_as_users_type_them(pendulum_run, tmp_path, monkeypatch, capsys):
    run_dir = pendulum_run.run_dir
    (tmp_path / "link").symlink_to(run_dir, target_is_directory=True)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(os.path.dirname(run_dir))
    # (HTML: in this process MuJoCo's GL backend was picked at import, before MUJOCO_GL=egl)
    assert render.main(["run/", "steps=5", "out=~/page.html"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("compiling and rolling out the policy ...\nrolled out in ")
    assert out.rstrip().endswith(f"wrote {tmp_path}/page.html") and (tmp_path / "page.html").is_file()
    monkeypatch.chdir(tmp_path)
    assert render.main(["link", "steps=5", "out=pages/page.html"]) == 0
    assert (tmp_path / "pages" / "page.html").stat().st_size > 0


def test_an_output_that_cannot_be_written_is_refused_before_the_rollout(pendulum_run, tmp_path,
                                                                       capsys):
    (tmp_path / "a-file").write_text("")
    for out, why in ((tmp_path, "is a directory: name the file to write"),
                     (tmp_path / "a-file" / "page.html", "is not a directory"),
                     ("/proc/catsac_jax/page.html", "making a directory in /proc fails")):
        assert render.main([pendulum_run.run_dir, f"out={out}"]) == 2
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: out={out} ") and why in lines[0], lines
        assert captured.out == ""  # nothing rolled out
    assert os.listdir(tmp_path) == ["a-file"]  # not even a temporary file


def test_grid_point_and_seed_pick_the_run_index():
    # a pure function of the config: that of conftest's `sweep_runs` grid, built without training
    cfg = resolve(tiny_config(**TINY, algo="catsac", seeds=2, sweep={"beta": SWEPT_BETAS}))
    assert render.run_index(cfg, 1, {"beta": 0.5}) == 3
    assert render.run_index(cfg, 0, {"beta": 0.1 + 1e-12}) == 0  # as typed from a printed value
    with pytest.raises(rundir.RunDirError, match="no grid point has beta=0.3"):
        render.run_index(cfg, 0, {"beta": 0.3})
    with pytest.raises(rundir.RunDirError, match=r"beta is swept in this run: give beta=<one of 0.1, 0.5>"):
        render.run_index(cfg, 0, {})


def test_missing_viewer_libraries_are_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv(viewer.ASSETS_ENV, str(tmp_path / "none"))
    with pytest.raises(viewer.AssetsMissing, match="python -m catsac_jax.tools.viewer fetch"):
        viewer.check_assets()


# Ellipsoids on the world body, on a named and on an unnamed body, among other geoms (no
# contacts: MJX has no ellipsoid-box collision).
ELLIPSOID_MODEL = """<mujoco><default><geom contype="0" conaffinity="0"/></default><worldbody>
  <geom type="plane" size="1 1 0.1"/>
  <geom type="ellipsoid" size="0.05 0.1 0.2" pos="0 0 2"/>
  <body name="torso" pos="0 0 1"><freejoint/>
    <geom type="sphere" size="0.1"/>
    <geom type="ellipsoid" size="0.3 0.2 0.1" pos="0.5 0 0" euler="0 0 30"/>
    <geom type="box" size="0.1 0.1 0.1" pos="0 0.4 0"/>
  </body>
  <body pos="1 0 1"><freejoint/><geom type="ellipsoid" size="0.2 0.1 0.1"/></body>
</worldbody></mujoco>"""


def test_ellipsoids_are_drawn_as_meshes_of_their_surface():
    """Brax's viewer has no ellipsoid (dmc/FishSwim, dmc/Swimmer*): the scene draws each as a
    closed mesh on its surface, outward-facing, at its pose; every other geom as Brax does."""
    from brax import base
    from brax.io import json as brax_json
    from brax.io import mjcf

    system = mjcf.loads(ELLIPSOID_MODEL)
    states = [render._Bodies(base.Transform(pos=np.zeros((2, 3)), rot=np.tile([1.0, 0, 0, 0], (2, 1))))]
    with pytest.raises(KeyError):  # what the HTML format refused before
        brax_json.dumps(system, states)
    scene = json.loads(render.scene_json(system, states))
    assert {k: [g["name"] for g in v] for k, v in scene["geoms"].items()} == {
        "world": ["Plane", "Mesh"], "torso": ["Sphere", "Mesh", "Box"], "link 1": ["Mesh"]}
    meshes = {1: scene["geoms"]["world"][1], 3: scene["geoms"]["torso"][1],
              5: scene["geoms"]["link 1"][0]}  # geom id: its place in the scene
    for geom_id, mesh in meshes.items():
        vert, face = np.asarray(mesh["vert"]), np.asarray(mesh["face"])
        np.testing.assert_allclose(np.sum((vert / system.geom_size[geom_id]) ** 2, axis=1), 1.0,
                                   rtol=1e-6)
        np.testing.assert_allclose(mesh["pos"], system.geom_pos[geom_id], atol=1e-7)
        np.testing.assert_allclose(mesh["rot"], system.geom_quat[geom_id], atol=1e-7)
        a, b, c = (vert[face[:, i]] for i in range(3))
        assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c) > 0)  # outward
        edges = np.sort(np.concatenate([face[:, [0, 1]], face[:, [1, 2]], face[:, [2, 0]]]), axis=1)
        assert np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2)  # closed surface
    # The rest is Brax's own scene of the same model with the ellipsoids as spheres.
    types = np.asarray(system.geom_type)
    as_spheres = json.loads(brax_json.dumps(system.replace(geom_type=np.where(types == 4, 2, types)),
                                            states))
    as_spheres["geoms"]["world"][1], as_spheres["geoms"]["torso"][1] = meshes[1], meshes[3]
    as_spheres["geoms"]["link 1"][0] = meshes[5]
    assert scene == as_spheres
