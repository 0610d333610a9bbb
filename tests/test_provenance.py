"""Which code trained a run: the commit and the digest of uncommitted changes a segment records,
and the warning for a resume with other code (its lines in a real run: test_train.py)."""

import json
import subprocess

import pytest

from catsac_jax import provenance

GIT = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]


@pytest.fixture
def checkout(tmp_path):
    """A git checkout holding a package `pkg/` with one committed module."""
    package = tmp_path / "repo" / "pkg"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "learner.py").write_text("LR = 3e-4\n")
    (tmp_path / "repo" / ".gitignore").write_text("__pycache__/\n")
    subprocess.run([*GIT, "init", "-q"], cwd=package.parent, check=True)
    subprocess.run([*GIT, "add", "."], cwd=package.parent, check=True)
    subprocess.run([*GIT, "commit", "-qm", "first"], cwd=package.parent, check=True)
    return package


def test_the_changes_digest_names_the_code_not_the_commit_alone(checkout, tmp_path):
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=checkout, capture_output=True,
                          text=True).stdout.strip()
    assert provenance.commit(str(checkout)) == head
    assert provenance.changes(str(checkout)) == "none"
    (checkout / "__pycache__").mkdir()
    (checkout / "__pycache__" / "learner.pyc").write_bytes(b"\0")  # ignored: not code
    assert provenance.changes(str(checkout)) == "none"
    (checkout / "learner.py").write_text("LR = 1e-3\n")
    edited = provenance.changes(str(checkout))
    assert len(edited) == 12 and int(edited, 16) >= 0
    assert provenance.changes(str(checkout)) == edited  # the same code, the same digest
    (checkout / "learner.py").write_text("LR = 1e-2\n")
    assert provenance.changes(str(checkout)) not in (edited, "none")
    (checkout / "learner.py").write_text("LR = 3e-4\n")
    (checkout / "extra.py").write_text("X = 1\n")  # a new file the package would import
    untracked = provenance.changes(str(checkout))
    assert untracked not in (edited, "none")
    (checkout / "extra.py").write_text("X = 2\n")
    assert provenance.changes(str(checkout)) != untracked  # its contents count, not its name only
    outside = tmp_path / "plain"
    outside.mkdir()
    assert provenance.commit(str(outside)) == provenance.changes(str(outside)) == "unknown"


def _line(commit="a" * 40, changes="none", step=0):
    return {"event": "resume", "step": step, "commit": commit, "changes": changes}


def test_a_resume_with_other_code_is_named_and_unknown_code_is_not_guessed():
    before = [_line(step=0), _line(step=300)]
    assert provenance.other_code(before, _line()) is None  # the same code
    assert provenance.other_code([], _line()) is None  # a run directory from before the record
    other = provenance.other_code(before, _line(commit="b" * 40))
    assert other.startswith("this run's last segment (from step 300) trained with commit "
                            "aaaaaaaaaaaa and it resumes with bbbbbbbbbbbb:")
    edited = provenance.other_code(before, _line(changes="0123456789ab"))
    assert "resumes with aaaaaaaaaaaa with uncommitted changes 0123456789ab" in edited
    assert provenance.other_code(before, _line(commit="unknown")) is None
    assert provenance.other_code([_line(changes="unknown")], _line(changes="0123456789ab")) is None


def test_the_record_is_read_back_without_a_line_cut_short(tmp_path):
    provenance.append(str(tmp_path), _line(step=0))
    provenance.append(str(tmp_path), _line(step=200))
    with open(tmp_path / provenance.FILE, "a") as fh:
        fh.write('{"event": "resume", "st')  # a kill mid-write
    assert [line["step"] for line in provenance.read(str(tmp_path))] == [0, 200]
    provenance.append(str(tmp_path), _line(step=400))  # on a line of its own after the cut one
    assert [line["step"] for line in provenance.read(str(tmp_path))] == [0, 200, 400]
    assert provenance.read(str(tmp_path / "elsewhere")) == []
    assert json.loads((tmp_path / provenance.FILE).read_text().splitlines()[0]) == _line(step=0)
