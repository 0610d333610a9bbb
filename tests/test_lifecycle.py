"""A run directory's pieces on their own: the lock, a checkpoint's file list, the metrics
coverage a resume needs, files written whole (the CLI cases are in test_reliability.py)."""

import os

import pytest

from catsac_jax import rundir
from catsac_jax.config import ConfigError
from catsac_jax.rundir import checkpoints, lifecycle


def test_one_lock_per_directory_until_released(tmp_path):
    with lifecycle.RunLock() as first:
        first.claim(str(tmp_path), "resume=x")
        with lifecycle.RunLock() as second, pytest.raises(ConfigError) as err:
            second.claim(str(tmp_path), "resume=x")
        assert str(err.value).startswith("resume=x is in use: another process is training in it")
    with lifecycle.RunLock() as again:  # released with the first
        again.claim(str(tmp_path), "resume=x")


def test_a_checkpoints_file_list_finds_a_cut_removed_or_changed_file(tmp_path):
    step = tmp_path / "300"
    (step / "default" / "d").mkdir(parents=True)
    (step / "default" / "d" / "a").write_bytes(b"x" * 1000)
    (step / "default" / "_METADATA").write_text("{}")
    assert checkpoints.damage(str(step)) is None  # no list: trusted, checked by reading it
    checkpoints.write_file_list(str(step))
    assert checkpoints.damage(str(step)) is None
    (step / "default" / "d" / "a").write_bytes(b"y" * 1000)
    assert checkpoints.damage(str(step)) == "default/d/a has changed since it was written (checksum)"
    (step / "default" / "d" / "a").write_bytes(b"y" * 10)
    assert checkpoints.damage(str(step)) == "default/d/a has 10 bytes, 1000 when written"
    (step / "default" / "_METADATA").unlink()
    assert checkpoints.damage(str(step)) == "default/_METADATA is missing"
    (step / checkpoints.FILES).write_text('{"cut')
    assert checkpoints.damage(str(step)).startswith("its file list catsac_files.json cannot be read")


def test_metrics_coverage_is_the_last_step_every_run_has_a_row_for():
    rows = [{"step": s, "seed": seed} for s in (100, 200, 300) for seed in (0, 1)]
    assert lifecycle.metrics_coverage(rows, runs=2, eval_every=100) == 300
    assert lifecycle.metrics_coverage(rows[:-1], runs=2, eval_every=100) == 200  # a row cut
    assert lifecycle.metrics_coverage(rows[2:], runs=2, eval_every=100) == 0  # step 100 lost
    assert lifecycle.metrics_coverage([], runs=2, eval_every=100) == 0


def test_a_file_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """rundir.write_atomically, behind every file a run, plot, render, evaluate or export
    writes whole: text or bytes under the name, the previous content until then, and after a
    failed write (a full disk) the previous file as it was and no temporary file."""
    path = str(tmp_path / "f.json")
    rundir.write_atomically(path, '{"a": 1}')
    rundir.write_atomically(path + ".bin", b"\x00\x01", ".incomplete")
    assert open(path).read() == '{"a": 1}' and open(path + ".bin", "rb").read() == b"\x00\x01"
    real_replace = os.replace

    def full(src, dst):
        assert open(src).read() == '{"a": 2}' and open(dst).read() == '{"a": 1}'
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rundir.os, "replace", full)
    with pytest.raises(OSError, match="No space left"):
        rundir.write_atomically(path, '{"a": 2}')
    monkeypatch.setattr(rundir.os, "replace", real_replace)
    assert open(path).read() == '{"a": 1}' and sorted(os.listdir(tmp_path)) == ["f.json", "f.json.bin"]
