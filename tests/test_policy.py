"""A trained policy outside the trainer: `policy.load` from a run directory and the exported
file `policy.load_exported` reads, against the trainer's own evaluation actions."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from catsac_jax import policy, train
from catsac_jax.algo import learner
from tests.helpers import REPO, SWEPT_BETAS, TINY, cli_env, main_in_process, tiny_config

pytestmark = pytest.mark.slow  # trains a tiny run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A finished CAT-SAC run of 2 seeds over a 2-point beta grid (4 runs on the run axis)."""
    cfg = tiny_config(**{**TINY, "algo": "catsac", "seeds": 2, "total_steps": 300,
                         "checkpoint_every": 300, "sweep": {"beta": SWEPT_BETAS},
                         "run_dir": str(tmp_path_factory.mktemp("policy") / "run")})
    return train.run(cfg, progress=False)


def _trainer_actions(run, index, obs):
    """The evaluation's deterministic actions of run `index`, as the trainer computes them."""
    one = jax.tree.map(lambda x: x[index], run.state.learner)
    return np.asarray(jax.jit(learner.policy_action)(one, obs))


OBS = np.random.default_rng(0).normal(size=(7, 2)).astype(np.float32)  # `fast`: 2 observations


def test_loaded_and_exported_policies_act_as_the_trainer_bitwise(run, tmp_path):
    members = [(b, s) for b in SWEPT_BETAS for s in (0, 1)]  # the run axis: grid point, then seed
    for index, (beta, seed) in enumerate(members):
        act = policy.load(run.run_dir, seed=seed, point={"beta": beta})
        want = _trainer_actions(run, index, OBS)
        np.testing.assert_array_equal(np.asarray(act(OBS)), want)
        # one observation acts as a batch of one does
        np.testing.assert_array_equal(np.asarray(act(OBS[0])), _trainer_actions(run, index, OBS[:1])[0])
    path = tmp_path / "p.policy"
    info = policy.export(run.run_dir, str(path), seed=1, point={"beta": SWEPT_BETAS[1]})
    assert info["obs_dim"] == 2 and info["act_dim"] == 1 and info["hidden"] == [16, 16]
    assert (info["env"], info["algo"], info["step"], info["seed"]) == ("fast", "catsac", 300, 1)
    assert len(info["commit"]) == 40 and os.listdir(tmp_path) == ["p.policy"]
    exported = policy.load_exported(str(path))
    np.testing.assert_array_equal(np.asarray(exported(OBS)), _trainer_actions(run, 3, OBS))


def test_a_sampling_policy_needs_a_key_and_samples_within_the_action_bounds(run):
    act = policy.load(run.run_dir, point={"beta": SWEPT_BETAS[0]}, deterministic=False)
    a, b = act(OBS, jax.random.PRNGKey(0)), act(OBS, jax.random.PRNGKey(1))
    assert np.all(np.abs(np.asarray(a)) <= 1) and not np.array_equal(a, b)
    # the trainer's own sampled action under the same key: the actor's mean and log-std,
    # not noise that ignores them
    one = jax.tree.map(lambda x: x[0], run.state.learner)
    want = jax.jit(learner.policy_action)(one, OBS, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(a), np.asarray(want), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="needs act\\(obs, key\\)"):
        act(OBS)
    with pytest.raises(ValueError, match="deterministic: it takes no key"):
        policy.load(run.run_dir, point={"beta": SWEPT_BETAS[0]})(OBS, jax.random.PRNGKey(0))


def test_an_exported_policy_loads_with_jax_and_flax_alone(run, tmp_path):
    """In a fresh process where orbax, Brax, MuJoCo and the trainer's run directory, envs,
    loop and host side cannot be imported."""
    path = tmp_path / "p.policy"
    policy.export(run.run_dir, str(path), point={"beta": SWEPT_BETAS[0]})
    np.save(tmp_path / "obs.npy", OBS)
    # Every top-level module imported must be jax's, flax's or what they import themselves
    # (numpy, msgpack, ...): nothing the trainer alone needs (optax, orbax, brax, mujoco,
    # gymnasium, yaml, omegaconf, tensorboardX, ...), and none of catsac_jax's other layers.
    script = ("import sys\n"
              "import jax, flax.linen, flax.serialization, numpy\n"
              "before = set(sys.modules)\n"
              "import numpy as np\n"
              "from catsac_jax import policy\n"
              f"act = policy.load_exported({str(path)!r})\n"
              f"obs = np.load({str(tmp_path / 'obs.npy')!r})\n"
              f"np.save({str(tmp_path / 'act.npy')!r}, np.asarray(act(obs)))\n"
              "print('\\n'.join(sorted(set(sys.modules) - before)))\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=REPO, env=cli_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "act.npy"), _trainer_actions(run, 0, OBS))
    imported = set(proc.stdout.split())
    ours = {m for m in imported if m.startswith("catsac_jax")}
    assert ours <= {"catsac_jax", "catsac_jax.config", "catsac_jax.errors", "catsac_jax.policy",
                    "catsac_jax.provenance", "catsac_jax.algo",
                    "catsac_jax.algo.networks",
                    "catsac_jax.algo.distributions", "catsac_jax.algo.precision"}, sorted(ours)
    others = {m.split(".")[0] for m in imported} - {"catsac_jax"}
    forbidden = {"optax", "orbax", "brax", "mujoco", "mujoco_playground", "gymnasium", "yaml",
                 "omegaconf", "tensorboardX", "tqdm", "wandb", "matplotlib", "chex", "scipy"}
    assert not others & forbidden, sorted(others & forbidden)


def test_what_is_not_a_run_or_not_in_it_is_refused(run, tmp_path):
    from catsac_jax.rundir import RunDirError

    with pytest.raises(RunDirError, match="has no config.yaml: not a catsac_jax run directory"):
        policy.load(str(tmp_path))
    with pytest.raises(RunDirError, match=r"seed=5 is not in this run \(seeds 0..1\)"):
        policy.load(run.run_dir, seed=5, point={"beta": SWEPT_BETAS[0]})
    with pytest.raises(RunDirError, match="beta is swept in this run: give beta=<one of 0.1, 0.5>"):
        policy.load(run.run_dir)


def test_what_is_not_an_exported_policy_is_refused(tmp_path):
    from flax import serialization

    bad = tmp_path / "bad.policy"
    bad.write_bytes(b"not msgpack at all")
    with pytest.raises(ValueError, match="is not an exported catsac_jax policy"):
        policy.load_exported(str(bad))
    # valid msgpack of something else (another tool's file, or another format version): the
    # format check, not the parser, refuses it
    for tree in ({"params": {}}, {"info": {"format": "catsac_jax.policy/0"}, "params": {}},
                 [1, 2, 3]):
        other = tmp_path / "other.policy"
        other.write_bytes(serialization.msgpack_serialize(tree))
        with pytest.raises(ValueError, match=r"is not an exported catsac_jax policy \(format "
                                             r"catsac_jax.policy/1\)"):
            policy.load_exported(str(other))


def test_paths_as_users_type_them(run, tmp_path, monkeypatch):
    run_dir = os.path.abspath(run.run_dir)
    monkeypatch.chdir(os.path.dirname(run_dir))
    want = _trainer_actions(run, 0, OBS)
    act = policy.load(os.path.basename(run_dir), point={"beta": SWEPT_BETAS[0]})  # relative
    np.testing.assert_array_equal(act(OBS), want)
    monkeypatch.setenv("HOME", os.path.dirname(run_dir))
    policy.export(f"~/{os.path.basename(run_dir)}", "~/p.policy", point={"beta": SWEPT_BETAS[0]})
    np.testing.assert_array_equal(policy.load_exported("~/p.policy")(OBS), want)


def test_the_command_line_exports_every_chosen_run(run, tmp_path, monkeypatch):
    monkeypatch.chdir(os.path.dirname(os.path.abspath(run.run_dir)))
    name = os.path.basename(run.run_dir)
    code, out, err = main_in_process(policy.main, [name + "/"])
    assert code == 0, err
    members = [(b, s) for b in SWEPT_BETAS for s in (0, 1)]
    assert out.splitlines() == [f"wrote {name}/policies/seed{s}_beta{b}.policy (step 300)"
                                for b, s in members]
    for index, (beta, seed) in enumerate(members):
        info, _ = policy.read_exported(f"{name}/policies/seed{seed}_beta{beta}.policy")
        assert (info["seed"], info["point"]) == (seed, {"beta": beta})
        np.testing.assert_array_equal(
            policy.load_exported(f"{name}/policies/seed{seed}_beta{beta}.policy")(OBS),
            _trainer_actions(run, index, OBS))
    code, out, _ = main_in_process(policy.main, [name, "seed=1", "beta=0.5", f"out={tmp_path}/one"])
    assert code == 0 and os.listdir(tmp_path / "one") == ["seed1_beta0.5.policy"]
    for args, message in ((["nowhere"], "nowhere does not exist"),
                          ([name, "seed=7"], "seed=7 is not in this run"),
                          ([name, "seed=x"], "seed=x: seed takes a number"),
                          ([], "usage: python -m catsac_jax.policy RUN_DIR")):
        code, out, err = main_in_process(policy.main, args)
        assert code == 2 and out == "" and err.startswith("error: ") and message in err, (args, err)


def test_an_onnx_export_acts_as_the_trainer_in_onnxruntime(run, tmp_path):
    import onnxruntime

    path = tmp_path / "p.onnx"
    info = policy.export(run.run_dir, str(path), seed=1, point={"beta": SWEPT_BETAS[1]}, format="onnx")
    assert info["format"] == "onnx" and os.listdir(tmp_path) == ["p.onnx"]
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"obs": OBS})[0], _trainer_actions(run, 3, OBS),
                               rtol=0, atol=1e-6)
    meta = session.get_modelmeta().custom_metadata_map
    assert (meta["seed"], meta["step"], meta["algo"], meta["point"]) == ("1", "300", "catsac",
                                                                         '{"beta": 0.5}')
    with pytest.raises(ValueError, match="format=tflite is not one of: policy, onnx"):
        policy.export(run.run_dir, str(tmp_path / "x"), format="tflite")


def test_the_command_line_exports_onnx_files_or_says_what_is_missing(run, tmp_path, monkeypatch):
    import onnxruntime

    out = tmp_path / "onnx"
    code, stdout, _ = main_in_process(policy.main, [run.run_dir, "seed=0", "format=onnx", f"out={out}"])
    assert code == 0 and sorted(os.listdir(out)) == ["seed0_beta0.1.onnx", "seed0_beta0.5.onnx"]
    assert f"wrote {out / 'seed0_beta0.5.onnx'} (step 300)" in stdout
    session = onnxruntime.InferenceSession(str(out / "seed0_beta0.5.onnx"),
                                           providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"obs": OBS})[0], _trainer_actions(run, 2, OBS),
                               rtol=0, atol=1e-6)
    code, _, err = main_in_process(policy.main, [run.run_dir, "format=tflite"])
    assert code == 2 and err == "error: format=tflite is not one of: policy, onnx\n"
    monkeypatch.setitem(sys.modules, "onnx", None)  # an environment without the extra
    code, _, err = main_in_process(policy.main, [run.run_dir, "format=onnx", f"out={tmp_path / 'no'}"])
    assert code == 2 and err.startswith("error: format=onnx needs the onnx package: pip install "
                                        '"catsac_jax[onnx]"'), err
    assert not (tmp_path / "no").exists()


def test_the_recorded_commit_is_this_codes_or_unknown(tmp_path):
    """An export records the commit of the checkout the package is in; a copy of the package
    inside another repository (an install in a project's .venv) is not that repository's code."""
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True,
                          text=True).stdout.strip()
    assert policy.commit() == head
    project = tmp_path / "project"
    installed = project / ".venv" / "lib" / "site-packages" / "catsac_jax"
    installed.mkdir(parents=True)
    (installed / "__init__.py").write_text("")
    (project / "train.py").write_text("")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], cwd=project, check=True)
    subprocess.run([*git, "add", "train.py"], cwd=project, check=True)
    subprocess.run([*git, "commit", "-qm", "project"], cwd=project, check=True)
    assert policy.commit(str(installed)) == "unknown"
    assert policy.commit(str(tmp_path)) == "unknown"  # no repository at all
    subprocess.run([*git, "add", "-f", "."], cwd=project, check=True)  # vendored: tracked
    subprocess.run([*git, "commit", "-qm", "vendored"], cwd=project, check=True)
    vendored = subprocess.run(["git", "rev-parse", "HEAD"], cwd=project, capture_output=True,
                              text=True).stdout.strip()
    assert policy.commit(str(installed)) == vendored
