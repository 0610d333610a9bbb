"""What a new user meets after training, typed as they type it: the worked user env of
docs/usage.md trained, evaluated, plotted and (refused) rendered; evaluate's and the policy
API's answers to slips; plot's labels of SAC beside CAT-SAC; the messages for a directory that
is not a run."""

import os
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

from catsac_jax import plot, policy
from tests.helpers import REPO, cli_env

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

USAGE = os.path.join(REPO, "docs", "usage.md")
# The docs' command trains 20000 steps at the paper's sizes; the test the same with tiny ones.
TINY = ["hidden_size=16", "curiosity_hidden_size=16", "curiosity_layers=2", "curiosity_features=8",
        "batch_size=32", "learning_starts=200", "eval_every=200", "eval_episodes=2",
        "curiosity_update_every=100", "curiosity_batches=3", "buffer_size=2000"]


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def _blocks(section: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", section, re.S)


def _run(args, cwd, timeout=600):
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=cli_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def user_env(tmp_path_factory):
    """The docs' point_goal.py in a fresh directory, trained by the docs' command (tiny sizes,
    1000 steps)."""
    where = tmp_path_factory.mktemp("user")
    section = _section(open(USAGE).read(), "An env of your own")
    (code,), (commands,) = _blocks(section, "python"), _blocks(section, "bash")
    (where / "point_goal.py").write_text(code)
    lines = [shlex.split(line.split("#")[0]) for line in commands.strip().splitlines()]
    train = [a if not a.startswith("total_steps=") else "total_steps=1000" for a in lines[0]]
    proc = _run(train[2:] + TINY, where)
    assert proc.returncode == 0, proc.stderr
    return where, lines, proc


def test_the_worked_user_env_trains_evaluates_plots_and_refuses_a_render(user_env):
    where, lines, trained = user_env
    assert lines[0][:3] == ["python", "-m", "catsac_jax.train"] and len(lines) == 4
    assert "done: step 1000" in trained.stdout
    evaluated = _run(lines[1][2:] + ["episodes=5"], where)
    assert evaluated.returncode == 0, evaluated.stderr
    assert (where / "runs" / "point" / "eval").is_dir()
    plotted = _run(lines[2][2:], where)
    assert plotted.returncode == 0 and (where / "runs" / "point" / "plots").is_dir(), plotted.stderr
    rendered = _run(lines[3][2:], where)
    assert rendered.returncode == 2
    assert rendered.stderr.strip().splitlines() == [
        "error: this env (PointGoal) has no MuJoCo model to draw: render needs one (Brax's, "
        "Playground's and Gymnasium's envs have one); a pure-JAX env is evaluated and plotted, "
        "not rendered"]
    assert not (where / "runs" / "point" / "render").exists()


def test_the_done_line_says_what_to_run_next_and_its_commands_run(user_env):
    where, _, trained = user_env
    nxt = next(line for line in trained.stdout.splitlines() if line.startswith("next: "))
    commands = [part.strip().rsplit(" (", 1)[0] for part in nxt[len("next: "):].split("),")]
    # no render: a pure-JAX env has nothing to draw (render refuses it, as tested above)
    assert [c.split()[2] for c in commands] == ["catsac_jax.plot", "catsac_jax.evaluate"]
    proc = _run(shlex.split(commands[0])[2:], where)  # plot, as printed
    assert proc.returncode == 0, proc.stderr


def test_evaluate_names_its_step_actions_and_episodes_and_why_a_file_differs(user_env, tmp_path):
    where, _, _ = user_env
    run = where / "runs" / "point"
    own = _run(["catsac_jax.evaluate", str(run), "episodes=2"], where)
    assert own.returncode == 0, own.stderr
    assert own.stdout.splitlines()[-3].startswith(
        "point_goal:make, step 1000: 2 deterministic episode(s) a policy, starting from each "
        "run's evaluation key at step 1000")
    policy.export(str(run), str(tmp_path / "p.policy"))
    exported = _run(["catsac_jax.evaluate", str(tmp_path / "p.policy"), "episodes=2",
                     "deterministic=false"], where)
    assert exported.returncode == 0, exported.stderr
    header = exported.stdout.splitlines()[-3]
    assert header.startswith("point_goal:make, step 1000: 2 sampled-action episode(s) a policy, "
                             "starting from eval_seed 0")
    assert "an exported file keeps no evaluation key" in header


@pytest.mark.parametrize("tool, typo, meant", [("evaluate", "episode=10", "episodes"),
                                               ("render", "step=10", "steps"),
                                               ("policy", "sed=1", "seed")])
def test_a_mistyped_option_is_named_with_what_was_meant(user_env, tool, typo, meant):
    where, _, _ = user_env
    proc = _run([f"catsac_jax.{tool}", "runs/point", typo], where)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"error: unknown option {typo.split('=')[0]!r}, did you mean {meant}?"), lines


def test_an_output_nothing_can_be_written_to_is_refused_before_the_episodes(user_env):
    where, _, _ = user_env
    proc = _run(["catsac_jax.evaluate", "runs/point", "out=/proc/x.json"], where)
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("error: out=/proc/x.json cannot be written: making a file in "
                                   "/proc fails (No such file or directory)")
    assert "compiling" not in proc.stdout  # refused before anything ran


def test_evaluate_alone_asks_only_for_the_run_directory():
    proc = _run(["catsac_jax.evaluate"], REPO)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].endswith("the following arguments are required: RUN_DIR")


def test_the_policy_api_answers_slips_in_one_line(user_env, tmp_path):
    where, _, _ = user_env
    run = str(where / "runs" / "point")
    act = policy.load(run)
    assert act(np.zeros(4, np.float32)).shape == (2,)
    with pytest.raises(ValueError, match=r"^obs has shape \(5,\): this policy takes \[4\] or "
                                         r"\[batch, 4\]"):
        act(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match=r"obs has shape \(3, 2\)"):
        act(np.zeros((3, 2), np.float32))
    path = str(tmp_path / "q.policy")
    policy.export(run, path)
    with pytest.raises(ValueError, match="is a directory, not an exported policy: policy.load"):
        policy.load_exported(run)
    with pytest.raises(ValueError, match="is a file, not a run directory: policy.load_exported"):
        policy.load(path)


def test_a_directory_that_is_not_a_run_is_named_as_such(user_env):
    where, _, _ = user_env
    (where / "notes").mkdir()
    cases = {("run_dir=notes",): "run_dir=notes already exists and is not a run directory "
                                 "(no config.yaml): pick a new one",
             ("resume=runs/nonexistent",): "resume=runs/nonexistent does not exist",
             ("resume=point_goal.py",): "resume=point_goal.py is a file, not a run directory"}
    for args, message in cases.items():
        proc = _run(["catsac_jax.train", *args], where)
        assert proc.returncode == 2 and proc.stderr.strip() == f"error: {message}", (args, proc.stderr)


def test_a_damaged_newest_checkpoint_names_the_older_one_to_use(user_env, tmp_path):
    import shutil

    where, _, _ = user_env
    copy = tmp_path / "point"
    shutil.copytree(where / "runs" / "point", copy)
    newest = copy / "checkpoints" / "1000"
    shard = max((p for p in newest.rglob("*") if p.is_file() and p.name != "catsac_files.json"),
                key=lambda p: p.stat().st_size)
    shard.write_bytes(shard.read_bytes()[:10])
    proc = _run(["catsac_jax.evaluate", str(copy)], where)
    assert proc.returncode == 2
    kept = sorted(int(n) for n in os.listdir(copy / "checkpoints") if n.isdigit())
    assert proc.stderr.strip().endswith(f"; step={kept[-2]} reads the newest older one kept"), proc.stderr
    again = _run(["catsac_jax.evaluate", str(copy), f"step={kept[-2]}", "episodes=2"], where)
    assert again.returncode == 0, again.stderr


def test_plot_labels_sac_by_what_it_uses(tmp_path):
    """SAC beside CAT-SAC with a smaller curiosity model (the README's quick run beside a SAC
    run): SAC's label names no curiosity key, and its diagnostics say it has one temperature
    and no levels."""
    runs = {}
    for name, algo in (("cat", ["algo=catsac", "curiosity_hidden_size=8"]), ("sac", ["algo=sac"])):
        keys = [k for k in TINY if not k.startswith("curiosity_hidden_size")]
        proc = _run(["catsac_jax.train", "env=tests.user_envs:make_falling_point", "total_steps=400",
                     "episode_length=100", *keys, *algo, f"run_dir={tmp_path / name}"], REPO)
        assert proc.returncode == 0, proc.stderr
        runs[name] = str(tmp_path / name)
    curves = plot.load([runs["cat"], runs["sac"]])
    labels = [c.label for c in curves]
    # the curiosity model's size applies to CAT-SAC alone: env/algo tells the two apart
    assert labels == ["tests.user_envs:make_falling_point/catsac",
                      "tests.user_envs:make_falling_point/sac"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plot.diagnostics(curves, plt)
    titles = [ax.get_title() for ax in fig.axes]
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert any(t.endswith("temperature alpha per curiosity level") for t in titles[:3])
    assert any(t.endswith("temperature alpha (one, global)") for t in titles[3:])
    assert "no curiosity model (SAC)" in texts
    # the empty panel keeps the run's step axis, not an empty plot's 0..1 (read as "200m")
    sac_alpha, sac_levels = fig.axes[3], fig.axes[4]
    assert sac_levels.get_xlim() == sac_alpha.get_xlim() and sac_levels.get_xlim()[1] > 100
