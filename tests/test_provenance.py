"""Which code trained a run: the commit and the digest of uncommitted changes a segment records,
and the warning for a resume with other code (its lines in a real run: test_train.py)."""

import json
import os
import subprocess

import pytest

from catsac_jax import provenance
from experiments import revision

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


def test_the_digest_follows_the_files_not_the_git_settings_or_other_files(checkout):
    (checkout / "learner.py").write_text("LR = 1e-3\n")
    edited = provenance.changes(str(checkout))
    for key, value in (("diff.noprefix", "true"), ("color.ui", "always"),
                       ("diff.external", "/bin/false"), ("core.quotePath", "true")):
        subprocess.run(["git", "config", key, value], cwd=checkout, check=True)
    assert provenance.changes(str(checkout)) == edited
    (checkout / "learner.py.swp").write_bytes(b"\0")  # an editor's file: not code
    (checkout / "runs" / "a").mkdir(parents=True)  # a run directory inside the package
    (checkout / "runs" / "a" / "metrics.csv").write_text("step\n")
    assert provenance.changes(str(checkout)) == edited
    (checkout / "\u00e9t\u00e9.py").write_text("X = 1\n")  # a name git would quote
    quoted = provenance.changes(str(checkout))
    assert quoted not in (edited, "none", "unknown")
    with open(os.fsencode(checkout) + b"/\xff.py", "w") as fh:  # a name that is not UTF-8
        fh.write("Y = 1\n")
    assert provenance.changes(str(checkout)) not in (quoted, "none", "unknown")
    (checkout / "learner.py").unlink()  # deleted, not committed
    assert provenance.changes(str(checkout)) not in (edited, "none", "unknown")


def _line(commit="a" * 40, changes="none", step=0):
    return {"event": "resume", "step": step, "commit": commit, "changes": changes}


def test_a_resume_is_compared_with_the_code_that_trained_its_checkpoint():
    record = [_line(step=0), _line(commit="b" * 40, step=300)]
    assert provenance.other_code(record, 300, _line()) is None  # steps 0-300 were code a's
    other = provenance.other_code(record, 600, _line())
    assert other == ("the checkpoint at step 600 was trained with commit bbbbbbbbbbbb and this "
                     "resume runs aaaaaaaaaaaa: its results from here on come from other code "
                     f"({provenance.FILE} in the run directory lists each segment's)")
    # a segment that started at the step it is resumed from again trained none of it
    assert provenance.trained(record + [_line(commit="c" * 40, step=600)], 600)["commit"] == "b" * 40
    assert provenance.trained(record, 0)["step"] == 0  # the step-0 checkpoint: the start's
    assert provenance.other_code([], 300, _line()) is None  # a run directory from before the record
    edited = provenance.other_code(record, 300, _line(changes="0123456789ab"))
    assert "this resume runs aaaaaaaaaaaa with uncommitted changes 0123456789ab" in edited
    assert provenance.other_code(record, 300, _line(commit="unknown")) is None
    # unknown changes on one side: the commits are still compared, the changes are not
    assert provenance.other_code([_line(changes="unknown")], 300, _line(changes="0123456789ab")) is None
    assert provenance.other_code([_line(changes="unknown")], 300, _line(commit="b" * 40)) is not None


def test_the_record_is_read_back_without_a_line_cut_short(tmp_path):
    provenance.append(str(tmp_path), _line(step=0))
    provenance.append(str(tmp_path), _line(step=200))
    with open(tmp_path / provenance.FILE, "a") as fh:
        fh.write('{"event": "resume", "st')  # a kill mid-write
    assert [line["step"] for line in provenance.read(str(tmp_path))] == [0, 200]
    provenance.append(str(tmp_path), _line(step=400))  # on a line of its own after the cut one
    assert [line["step"] for line in provenance.read(str(tmp_path))] == [0, 200, 400]
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / provenance.FILE).mkdir()  # unreadable: no record (its append says why)
    assert provenance.read(str(tmp_path / "dir")) == []
    assert provenance.read(str(tmp_path / "elsewhere")) == []
    assert json.loads((tmp_path / provenance.FILE).read_text().splitlines()[0]) == _line(step=0)


def test_a_figures_stamp_names_the_code_that_made_it_not_the_results_it_wrote(tmp_path, monkeypatch):
    """experiments.revision.stamp, which benchmarks and studies print under their tables: the
    short commit while catsac_jax/ and experiments/ hold its code, whatever they wrote into
    experiments/results/; a digest as soon as either's code differs."""
    repo = tmp_path / "repo"
    for folder, module in (("catsac_jax", "learner.py"), ("experiments", "bench.py")):
        (repo / folder).mkdir(parents=True)
        (repo / folder / "__init__.py").write_text("")
        (repo / folder / module).write_text("N = 1\n")
    for folder in ("results", "results_old"):  # the second is code's place, not results'
        (repo / "experiments" / folder).mkdir()
        (repo / "experiments" / folder / "bench.md").write_text("| old |\n")
    subprocess.run([*GIT, "init", "-q"], cwd=repo, check=True)
    subprocess.run([*GIT, "add", "."], cwd=repo, check=True)
    subprocess.run([*GIT, "commit", "-qm", "first"], cwd=repo, check=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True,
                          text=True).stdout.strip()
    assert revision.stamp(str(repo)) == head[:7]
    (repo / "experiments" / "results" / "bench.md").write_text("| new |\n")  # a figure written
    (repo / "experiments" / "results" / "extra.py").write_text("")  # even one named .py
    assert revision.stamp(str(repo)) == head[:7]
    assert provenance.changes(str(repo / "experiments"), skip=("./results/",)) == "none"
    (repo / "experiments" / "results_old" / "bench.md").write_text("| new |\n")
    assert revision.stamp(str(repo)).startswith(f"{head[:7]} with uncommitted changes ")
    (repo / "experiments" / "results_old" / "bench.md").write_text("| old |\n")
    stamps = set()
    for path in ("experiments/bench.py", "catsac_jax/learner.py"):
        (repo / path).write_text("N = 2\n")
        stamp = revision.stamp(str(repo))
        assert stamp.startswith(f"{head[:7]} with uncommitted changes ")
        assert len(stamp.split()[-1]) == 12
        stamps.add(stamp)
    assert len(stamps) == 2  # the second edit changed the stamp again
    assert revision.stamp(str(tmp_path)) == "unknown"  # no checkout
    monkeypatch.setattr(provenance, "changes", lambda *a, **k: provenance.UNKNOWN)  # git failed
    assert revision.stamp(str(repo)) == f"{head[:7]} (uncommitted changes unknown)"
