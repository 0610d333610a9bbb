"""Which code trained a run directory: `provenance.jsonl`, one JSON line per start and resume.

Each line holds the step the segment starts at, the time, the git commit of the checkout that
holds this package, a digest of the package's files where they differ from that commit, the
package's and jax's versions, the backend and the device and process counts, all taken once
as the run starts (before it compiles). A resume whose code is not the code that trained the
checkpoint it resumes from says so in one warning line (a run resumed across a change of the
method mixes two objectives; `level_scale`'s cap was one such change).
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
# Plumbing only, and none of the user's settings that would change what it prints.
_GIT = ("git", "-c", "core.excludesFile=", "-c", "core.quotePath=off")


def _git(package_dir: str, *args: str) -> bytes | None:
    """The command's stdout, or None if git is missing, fails or hangs."""
    try:
        out = subprocess.run([*_GIT, *args], capture_output=True, cwd=package_dir, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def _tracked(package_dir: str) -> bool:
    """Whether the package is part of the checkout around it, not an untracked copy inside
    some other repository (an install in a project's virtual environment, a campaign's
    extracted commit), whose commit would say nothing of this code."""
    return _git(package_dir, "ls-files", "--error-unmatch", "__init__.py") is not None


def commit(package_dir: str | None = None) -> str:
    """The git commit of the checkout that holds this package (`package_dir`: its folder), or
    "unknown": outside a git checkout, before its first commit, and for an untracked copy."""
    package_dir = package_dir or PACKAGE_DIR
    if not _tracked(package_dir):
        return UNKNOWN
    out = _git(package_dir, "rev-parse", "--verify", "-q", "HEAD")
    return out.decode().strip() if out else UNKNOWN


def _blob_id(data: bytes) -> str:
    """git's object id of a file's contents (what `git hash-object` prints)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _split(listing: bytes) -> list[bytes]:
    return [name for name in listing.split(b"\0") if name]


def changes(package_dir: str | None = None, skip: tuple[str, ...] = ()) -> str:
    """"none" where the package's files are its commit's, else a digest (12 hex digits) of
    them (each tracked file's path and contents, and each untracked, not ignored `.py` file's:
    one the package could import); the same files give the same digest whatever the git
    settings and file times. "unknown" where there is no commit to compare with. `skip`: the
    folders under `package_dir` that hold no code (a results folder), left out on both sides."""
    package_dir = package_dir or PACKAGE_DIR
    skipped = tuple(os.fsencode(os.path.normpath(folder)) + b"/" for folder in skip)
    if commit(package_dir) == UNKNOWN:
        return UNKNOWN
    committed = _git(package_dir, "ls-tree", "-r", "-z", "--full-name", "HEAD", "--", ".")
    listed = _git(package_dir, "ls-files", "-z", "--", ".")
    others = _git(package_dir, "ls-files", "-z", "--others", "--exclude-standard", "--", ".")
    prefix = _git(package_dir, "rev-parse", "--show-prefix")
    if None in (committed, listed, others, prefix):
        return UNKNOWN
    prefix = prefix.strip()
    at_commit = {}
    for entry in _split(committed):  # "<mode> <type> <id>\t<path from the top>"
        meta, path = entry.split(b"\t", 1)
        if meta.split()[1] == b"blob":
            at_commit[path[len(prefix):]] = meta.split()[2].decode()
    names = _split(listed) + [n for n in _split(others) if n.endswith(b".py")]
    now = {}
    if skipped:
        at_commit = {name: blob for name, blob in at_commit.items()
                     if not name.startswith(skipped)}
        names = [name for name in names if not name.startswith(skipped)]
    for name in sorted(set(names)):
        try:
            with open(os.path.join(os.fsencode(package_dir), name), "rb") as fh:
                now[name] = _blob_id(fh.read())
        except FileNotFoundError:  # deleted, not yet committed
            continue
        except OSError:
            return UNKNOWN
    if now == at_commit:
        return "none"
    digest = hashlib.sha1()
    for name, blob in sorted(now.items()):
        digest.update(name + b"\0" + blob.encode() + b"\n")
    return digest.hexdigest()[:12]


def _version(package: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return UNKNOWN


def code() -> dict:
    """The running code and where it runs, as every line records it (taken once, as the run
    starts)."""
    import jax

    return {"commit": commit(), "changes": changes(), "catsac_jax": _version("catsac_jax"),
            "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": jax.device_count(), "processes": jax.process_count()}


def line(event: str, step: int, running: dict) -> dict:
    """The line of a segment ("start" or "resume") starting at `step` with the `running` code."""
    when = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return {"event": event, "step": step, "time": when, **running}


def append(run_dir: str, entry: dict) -> None:
    """One line more (OSError if it cannot be written), on a line of its own after one that a
    kill cut short."""
    path = os.path.join(run_dir, FILE)
    with open(path, "a+b") as fh:
        cut = fh.tell() > 0 and (fh.seek(-1, os.SEEK_END), fh.read(1))[1] != b"\n"
        fh.write((b"\n" if cut else b"") + json.dumps(entry).encode() + b"\n")


def read(run_dir: str) -> list[dict]:
    """The run's lines, oldest first; [] for a run directory made before they were kept, or a
    file that cannot be read (its append says why, in one line). A line cut short (a kill
    mid-write) or garbled is left out."""
    try:
        with open(os.path.join(run_dir, FILE), encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError:
        return []
    lines = []
    for raw in text.splitlines():
        try:
            entry = json.loads(raw)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and isinstance(entry.get("step"), int):
            lines.append(entry)
    return lines


def code_text(entry: dict) -> str:
    """A line's code as a warning names it: the short commit, and its changes' digest."""
    text = str(entry.get("commit", UNKNOWN))[:12]
    changed = entry.get("changes") not in ("none", UNKNOWN, None)
    return f"{text} with uncommitted changes {entry['changes']}" if changed else text


def trained(previous: list[dict], step: int) -> dict | None:
    """The line of the segment that trained the checkpoint at `step`: the last one to start
    before it (the start itself for step 0); a segment that started at `step` trained none of
    it (it was stopped, crashed, or only finished a finished run). None without a record."""
    before = [entry for entry in previous if entry["step"] < step or entry["step"] == step == 0]
    return before[-1] if before else None


def other_code(previous: list[dict], step: int, running: dict) -> str | None:
    """The warning for a resume from the checkpoint at `step` whose `running` code is not the
    code that trained it, or None: the same, or not known on either side (no record, no git).
    Commits are compared where both are known, the uncommitted changes where both are too."""
    last = trained(previous, step)
    if last is None:
        return None
    known = [side for side in (last, running) if side.get("commit", UNKNOWN) != UNKNOWN]
    if len(known) < 2:
        return None
    same = last["commit"] == running["commit"] and (
        UNKNOWN in (last.get("changes", UNKNOWN), running.get("changes", UNKNOWN))
        or last.get("changes") == running.get("changes"))
    if same:
        return None
    return (f"the checkpoint at step {step} was trained with commit {code_text(last)} and this "
            f"resume runs {code_text(running)}: its results from here on come from other code "
            f"({FILE} in the run directory lists each segment's)")
