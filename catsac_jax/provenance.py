"""Which code trained a run directory: `provenance.jsonl`, one JSON line per start and resume.

Each line holds the step the segment starts at, the time, the git commit of the checkout that
holds this package, a digest of that checkout's uncommitted changes to the package, the
package's and jax's versions, the backend and the device and process counts. A resume with
other code than the run's last segment says so in one warning line (a run resumed across a
change of the method mixes two objectives; `level_scale`'s cap was one such change).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import subprocess

FILE = "provenance.jsonl"
UNKNOWN = "unknown"
PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


def _git(package_dir: str, *args: str) -> subprocess.CompletedProcess | None:
    try:
        return subprocess.run(["git", *args], capture_output=True, cwd=package_dir, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None


def _tracked(package_dir: str) -> bool:
    """Whether the package is part of the checkout around it, not an untracked copy inside
    some other repository (an install in a project's virtual environment), whose commit
    would say nothing of this code."""
    out = _git(package_dir, "ls-files", "--error-unmatch", "__init__.py")
    return out is not None and out.returncode == 0


def commit(package_dir: str | None = None) -> str:
    """The git commit of the checkout that holds this package (`package_dir`: its folder), or
    "unknown": outside a git checkout, and for an untracked copy inside another repository."""
    package_dir = package_dir or PACKAGE_DIR
    if not _tracked(package_dir):
        return UNKNOWN
    out = _git(package_dir, "rev-parse", "HEAD")
    return out.stdout.decode().strip() if out is not None and out.returncode == 0 else UNKNOWN


def changes(package_dir: str | None = None) -> str:
    """"none" where the package's files are as committed, else a digest (12 hex digits) of
    their uncommitted changes and of the untracked files in it (names and contents), so that
    two segments with the same digest ran the same code; "unknown" outside git."""
    package_dir = package_dir or PACKAGE_DIR
    if not _tracked(package_dir):
        return UNKNOWN
    diff = _git(package_dir, "diff", "HEAD", "--binary", "--", ".")
    untracked = _git(package_dir, "ls-files", "--others", "--exclude-standard", "-z", "--", ".")
    if diff is None or untracked is None or diff.returncode or untracked.returncode:
        return UNKNOWN
    names = sorted(n for n in untracked.stdout.decode().split("\0") if n)
    if not diff.stdout and not names:
        return "none"
    digest = hashlib.sha1(diff.stdout)
    for name in names:
        digest.update(name.encode() + b"\0")
        try:
            with open(os.path.join(package_dir, name), "rb") as fh:
                digest.update(fh.read())
        except OSError:
            return UNKNOWN
    return digest.hexdigest()[:12]


def _version(package: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return UNKNOWN


def entry(event: str, step: int) -> dict:
    """The line a segment starting at `step` writes ("start" or "resume")."""
    import jax

    return {"event": event, "step": step,
            "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "commit": commit(), "changes": changes(), "catsac_jax": _version("catsac_jax"),
            "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": jax.device_count(), "processes": jax.process_count()}


def append(run_dir: str, line: dict) -> None:
    """One line more (OSError if it cannot be written), on a line of its own after one that a
    kill cut short."""
    path = os.path.join(run_dir, FILE)
    with open(path, "a+b") as fh:
        cut = fh.tell() > 0 and (fh.seek(-1, os.SEEK_END), fh.read(1))[1] != b"\n"
        fh.write((b"\n" if cut else b"") + json.dumps(line).encode() + b"\n")


def read(run_dir: str) -> list[dict]:
    """The run's lines, oldest first; [] for a run directory made before they were kept. A
    line cut short (a kill mid-write) is left out."""
    try:
        with open(os.path.join(run_dir, FILE)) as fh:
            text = fh.read()
    except FileNotFoundError:
        return []
    lines = []
    for raw in text.splitlines():
        try:
            line = json.loads(raw)
        except json.JSONDecodeError:
            continue
        if isinstance(line, dict):
            lines.append(line)
    return lines


def code_text(line: dict) -> str:
    """A line's code as a warning names it: the short commit, and its changes' digest."""
    text = str(line.get("commit", UNKNOWN))[:12]
    changed = line.get("changes") not in ("none", None)
    return f"{text} with uncommitted changes {line['changes']}" if changed else text


def other_code(previous: list[dict], now: dict) -> str | None:
    """The warning for a resume whose code (commit and uncommitted changes) is not the last
    segment's, or None: the same, or either side unknown (no record, no git)."""
    if not previous:
        return None
    last = previous[-1]
    sides = [(line.get("commit", UNKNOWN), line.get("changes", UNKNOWN)) for line in (last, now)]
    if any(UNKNOWN in side for side in sides) or sides[0] == sides[1]:
        return None
    return (f"this run's last segment (from step {last.get('step', '?')}) trained with commit "
            f"{code_text(last)} and it resumes with {code_text(now)}: its results from here on "
            f"come from other code ({FILE} in the run directory lists each segment's)")
