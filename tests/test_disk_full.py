"""A disk that fills, on a real small filesystem (a tmpfs mounted for the test; it needs root):
every write of a run and of the tools after it ends in one line naming the path and what is
left, nothing half-written stays, and the run resumes elsewhere as if nothing had happened.
(tests/test_reliability.py simulates ENOSPC at each write; a real full filesystem fails inside
orbax's and tensorstore's writer threads instead.)"""

import contextlib
import os
import shutil
import subprocess
import sys

import pytest

from catsac_jax import train
from catsac_jax.rundir import checkpoints
from tests.helpers import REPO, cli_env, metrics, miniature_campaign, tiny_args

pytestmark = pytest.mark.slow  # trains or launches processes (make test-fast skips)

# A checkpoint of this run takes ~50 KiB at step 0 and ~270 KiB from step 200 (its buffer's
# 20000 slots compress less as they fill, by an amount that varies between runs): 600 KiB hold
# the first two; the tests fill the rest of the disk themselves.
ARGS = tiny_args(algo="sac", buffer_size=20000, total_steps=600, checkpoint_every=200)
DISK_KIB = 600


@contextlib.contextmanager
def tmpfs(path, kib: int):
    os.makedirs(path, exist_ok=True)
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"no small filesystem can be mounted here (needs root): {made.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


def _filled(path, leave_kib: int = 0):
    """Fill the filesystem holding `path` to the last block, then give back `leave_kib`."""
    filler = os.path.join(path, "filler")
    with open(filler, "wb", buffering=0) as fh, contextlib.suppress(OSError):
        while True:
            fh.write(b"\0" * 4096)
    os.truncate(filler, max(0, os.path.getsize(filler) - leave_kib * 1024))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("disk") / "whole"
    assert train.main([*ARGS, f"run_dir={run_dir}"]) == 0
    return metrics(run_dir)


def _leftovers(run_dir):
    return [name for name in os.listdir(os.path.join(run_dir, "checkpoints"))
            if checkpoints.TEMP_SUFFIX in name]


def _fill_after_checkpoint(monkeypatch, disk, step: int, leave_kib: int) -> None:
    """Fill `disk` right after the checkpoint at `step` is written, to `leave_kib` free: room
    for the metrics rows, not for the next checkpoint, however well that one compresses (its
    size varies from run to run by more than the margin a fixed disk size could leave)."""
    save = checkpoints.Checkpoints.save

    def save_then_fill(self, at, state, run_dir):
        save(self, at, state, run_dir)
        if at == step:
            _filled(disk, leave_kib)

    monkeypatch.setattr(checkpoints.Checkpoints, "save", save_then_fill)


def _stopped_in_one_line(capfd, run_dir) -> str:
    assert train.main([*ARGS, f"run_dir={run_dir}"]) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1, err[:20]
    return err[0]


def test_a_run_on_a_disk_that_fills_stops_in_one_line_and_resumes_elsewhere(tmp_path, monkeypatch,
                                                                           capfd, uninterrupted):
    """The room check refuses the checkpoint at step 400 before writing any of it."""
    with tmpfs(tmp_path / "small", DISK_KIB) as small:
        _fill_after_checkpoint(monkeypatch, small, step=200, leave_kib=96)
        run_dir = small / "run"
        line = _stopped_in_one_line(capfd, run_dir)
        assert line.startswith("error: no space for the checkpoint at step 400: the disk "
                               f"holding {run_dir / 'checkpoints'} has "), line
        assert " KiB free and it needs about " in line
        assert line.endswith(f"the checkpoint at step 200 is intact: free space, then "
                             f"python -m catsac_jax.train resume={run_dir}")
        assert sorted(os.listdir(run_dir / "checkpoints")) == ["0", "200"]
        assert not _leftovers(run_dir) and checkpoints.damage(str(run_dir / "checkpoints" / "200")) is None
        moved = tmp_path / "run"
        shutil.copytree(run_dir, moved)
    monkeypatch.undo()
    assert train.main([f"resume={moved}"]) == 0  # on a disk with room
    assert metrics(moved) == uninterrupted


def test_a_disk_that_fills_inside_orbax_is_one_line_and_leaves_no_temporary(tmp_path, monkeypatch,
                                                                            capfd, uninterrupted):
    """Without the room check (another process took the space between the check and the
    write), orbax's own writers hit ENOSPC: their error storm stays off stderr, their
    temporary directory is removed, and the run says what happened in one line."""
    monkeypatch.setattr(checkpoints, "SPACE_FACTOR", 0.0)
    monkeypatch.setattr(checkpoints, "SPACE_SLACK", 0)
    with tmpfs(tmp_path / "small", DISK_KIB) as small:
        _fill_after_checkpoint(monkeypatch, small, step=200, leave_kib=32)
        run_dir = small / "run"
        line = _stopped_in_one_line(capfd, run_dir)
        assert line.startswith("error: the checkpoint at step 400 could not be written (no "
                               f"space left on the disk holding {run_dir / 'checkpoints'}, "), line
        assert line.endswith(f"the checkpoint at step 200 is intact: free space or fix "
                             f"permissions, then python -m catsac_jax.train resume={run_dir}")
        assert sorted(os.listdir(run_dir / "checkpoints")) == ["0", "200"] and not _leftovers(run_dir)
        moved = tmp_path / "run"
        shutil.copytree(run_dir, moved)
    monkeypatch.undo()
    assert train.main([f"resume={moved}"]) == 0
    assert metrics(moved) == uninterrupted


@pytest.fixture(scope="module")
def drawable_run(tmp_path_factory):
    """A tiny run of an env with a MuJoCo model (render needs one): Gymnasium's, whose physics
    runs on the host, so that it compiles in seconds."""
    run_dir = tmp_path_factory.mktemp("drawable") / "run"
    assert train.main(tiny_args(env="gym/InvertedPendulum-v5", algo="sac", total_steps=200,
                                run_dir=run_dir)) == 0
    return run_dir


@pytest.mark.parametrize("tool, options", [
    ("evaluate", ["episodes=2"]),
    ("render", ["format=gif", "steps=5"]),
    ("policy", []),
], ids=["evaluate", "render", "policy"])
def test_the_tools_outputs_on_a_full_disk_are_one_line_and_leave_no_part(tmp_path, drawable_run,
                                                                         tool, options):
    run_dir = drawable_run
    with tmpfs(tmp_path / "full", 64) as full:
        _filled(full)
        target = full / ("out" if tool == "policy" else f"out.{'json' if tool == 'evaluate' else 'gif'}")
        proc = subprocess.run([sys.executable, "-m", f"catsac_jax.{tool}", str(run_dir), *options,
                               f"out={target}"], cwd=REPO, env=cli_env(), capture_output=True,
                              text=True, timeout=600)
        assert proc.returncode != 0
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"error: out={target} cannot be written: "), lines
        assert "no space left on the disk holding " in lines[0] and " free" in lines[0]
        assert sorted(os.listdir(full)) in (["filler"], ["filler", "out"])  # no partial file
        if (full / "out").is_dir():
            assert os.listdir(full / "out") == []


def test_a_campaign_on_a_disk_that_fills_stops_its_trainer_and_says_so_in_one_line(tmp_path):
    """Its log cannot be written: it goes on, saying so once; a write of its own fails: it
    stops the running trainer as Ctrl-C would (with a checkpoint) and ends in one line, where
    it ended in a traceback with the trainer left running."""
    heard = tmp_path / "heard"  # the trainer fills the disk, then the program writes to it
    with tmpfs(tmp_path / "disk", 200) as disk:
        proc = miniature_campaign(disk / "campaign.log", disk, heard, write=disk / "worker.log",
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    assert err == ""
    said = out.splitlines()
    assert sum("cannot be written ([Errno 28] No space left on device)" in line
               for line in said) == 1
    assert "step 19/300" in said[-2]
    assert said[-1].split("] ", 1)[1].startswith(
        "the campaign stops: [Errno 28] No space left on device")
    assert heard.read_text() == "SIGINT"
