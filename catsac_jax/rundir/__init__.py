"""What a run directory holds and how to read it, for the trainer and the tools that read runs
(`plot`, `render`) without importing the training loop.

A run directory exists only once it is resumable (config.yaml and a step-0 checkpoint); it is
finished once summary.json exists. metrics.csv may be read while the run is writing it.
"""

from __future__ import annotations

import contextlib
import csv
import difflib
import errno
import io
import json
import math
import os
import tempfile

import yaml
from omegaconf import OmegaConf

from catsac_jax.config import SWEEPABLE, Config, ConfigError, members, value_text

METRICS_FILE = "metrics.csv"
CONFIG_FILE = "config.yaml"
SUMMARY_FILE = "summary.json"
CHECKPOINT_DIR = "checkpoints"
SKIPPED_DIR = "skipped-checkpoints"  # where a resume sets aside the checkpoints it could not use
DIVERGED_FILE = "diverged.json"  # how a run that stopped on non-finite values ended
INT_COLUMNS = ("step", "seed")


class RunDirError(ConfigError):
    """A path that is not a usable run directory, or an output that cannot be written: bad
    input, so one line (and exit 2) like every ConfigError."""


def user_path(path: str | None) -> str | None:
    """A directory as a user may type it (`~/runs/a`, `runs/a/`) in the one form every reader
    and every printed hint uses: `~` expanded, no trailing separator; relative paths stay
    relative (to the working directory, which a run never changes)."""
    if path is None:
        return None
    path = os.path.expanduser(path)
    return path.rstrip(os.sep) or os.sep


def check_writable(path: str, what: str, probe: bool = False) -> None:
    """RunDirError naming `what` unless this process can write in the directory `path` or, if it
    does not exist yet, create it, so that a read-only filesystem, missing permission or a
    full disk show before a run compiles for minutes. A directory that does not exist yet is
    tried by making and removing one in its nearest existing ancestor (nothing is left behind);
    an existing one (a resume's) is only asked (`access`), so that a refused resume leaves it
    as it was, modification time included; with `probe` (an output's directory) a file is
    made and removed in it, since `access` answers yes for root where nothing can be written
    (/proc, /sys)."""
    parent = os.path.abspath(path)
    while not os.path.lexists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise RunDirError(f"{what} cannot be written: {parent} is not a directory")
    if parent == os.path.abspath(path):
        if not os.access(parent, os.W_OK | os.X_OK):
            raise RunDirError(f"{what} cannot be written: no permission to write in it, or its "
                              "filesystem is read-only")
        if probe:
            try:
                fd, name = tempfile.mkstemp(prefix=".catsac_jax-probe-", dir=parent)
                os.close(fd)
                os.remove(name)
            except OSError as err:
                raise RunDirError(f"{what} cannot be written: making a file in {parent} fails "
                                  f"({err.strerror or err})") from None
        return
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".catsac_jax-probe-", dir=parent))
    except OSError as err:
        raise RunDirError(f"{what} cannot be written: making a directory in {parent} fails "
                          f"({err.strerror or err})") from None


def free_bytes(path: str) -> int | None:
    """Bytes an unprivileged writer may still use on the filesystem holding `path` (or its
    nearest existing ancestor); None where that cannot be read."""
    path = os.path.abspath(path)
    while not os.path.exists(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    try:
        stat = os.statvfs(path)
    except OSError:
        return None
    return stat.f_bavail * stat.f_frsize


def size_text(nbytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(nbytes) < 1024 or unit == "GiB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    raise AssertionError  # not reached


def disk_is_full(err: BaseException) -> bool:
    """Whether `err` (an OSError, or orbax's and tensorstore's wrappers of one) is ENOSPC."""
    return getattr(err, "errno", None) == errno.ENOSPC or "No space left on device" in str(err)


def write_failure(path: str, err: BaseException) -> str:
    """How a failed write of `path` reads in a one-line error: the reason, the path and, for a
    full disk, what is left on it."""
    reason = getattr(err, "strerror", None) or str(err).strip().splitlines()[0]
    if disk_is_full(err):
        free = free_bytes(path)
        left = "" if free is None else f", {size_text(free)} free"
        return f"no space left on the disk holding {path}{left}"
    return f"{reason} ({path})"


def cannot_create(what: str, err: OSError, path: str | None = None) -> RunDirError:
    """The one-line error for a run directory or output whose write failed (`err`); `path`
    is what was being written where the error does not name it (a write, not an open)."""
    path = getattr(err, "filename", None) or path
    if path:
        return RunDirError(f"{what} cannot be written: {write_failure(path, err)}")
    return RunDirError(f"{what} cannot be written: {err.strerror or err}")


def config_yaml(cfg: Config) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def load_config(path: str) -> Config:
    """A config.yaml as a typed Config (keys it lacks take their defaults)."""
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), OmegaConf.load(path)))


def no_config(run_dir: str) -> RunDirError:
    """Why `run_dir` is not a run directory: it does not exist, is a file, or lacks config.yaml."""
    if not os.path.exists(run_dir):
        return RunDirError(f"{run_dir} does not exist")
    if not os.path.isdir(run_dir):
        return RunDirError(f"{run_dir} is a file, not a run directory")
    return RunDirError(f"{run_dir} has no {CONFIG_FILE}: not a catsac_jax run directory")


def read_config(run_dir: str) -> dict:
    """config.yaml as a plain dict; RunDirError if there is none."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise no_config(run_dir)
    with open(path) as fh:
        return yaml.safe_load(fh) or {}


def run_config(run_dir: str) -> Config:
    """A run directory's config.yaml as a typed Config; RunDirError (one line) where there is
    none or it cannot be read (edited, damaged)."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise no_config(run_dir)
    try:
        return load_config(path)
    except Exception as err:  # OSError, YAML's and OmegaConf's errors
        lines = str(err).strip().splitlines()
        raise RunDirError(f"{path} cannot be read ({type(err).__name__}: "
                          f"{lines[0] if lines else ''})") from None


def read_metrics(run_dir: str, last_step: int | None = None) -> list[dict]:
    """metrics.csv rows, typed: int step and seed, float or "" elsewhere (floats are written
    as repr, so the round trip is exact); string columns (none yet) stay strings.

    Rows past `last_step` are dropped, and so is a last line cut short by a kill or still being
    written. No file yet (a run still compiling) reads as no rows."""
    path = os.path.join(run_dir, METRICS_FILE)
    if not os.path.exists(path):
        return []
    with open(path, newline="") as fh:
        text = fh.read()
    if not text.endswith("\n"):  # the last line is incomplete
        text = text[:text.rfind("\n") + 1]
    rows = [r for r in csv.DictReader(io.StringIO(text, newline=""))
            if None not in r.values() and r["step"].isdigit()
            and (last_step is None or int(r["step"]) <= last_step)]
    return [{k: _typed(k, v) for k, v in row.items()} for row in rows]


def _typed(name: str, value: str):
    if name in INT_COLUMNS:
        return int(value)
    if value == "":
        return ""
    try:
        return float(value)
    except ValueError:
        return value


def checkpoint_steps(run_dir: str) -> list[int]:
    """The finished checkpoints' steps, newest first, read without opening them (orbax writes
    each into a temporary name and renames it to the step number when complete)."""
    directory = os.path.join(run_dir, CHECKPOINT_DIR)
    names = os.listdir(directory) if os.path.isdir(directory) else []
    return sorted((int(n) for n in names if n.isdigit()), reverse=True)


def latest_checkpoint(run_dir: str) -> int | None:
    """The newest finished checkpoint step."""
    steps = checkpoint_steps(run_dir)
    return steps[0] if steps else None


def write_atomically(path: str, content: str | bytes, temporary: str = ".tmp") -> None:
    """`content` into `path` whole or not at all: written under `path + temporary`, then
    renamed, so a reader never sees half a file under the name (nor a previous file changed).
    A write that fails (a full disk) leaves no temporary file and raises its OSError."""
    try:
        with open(path + temporary, "wb" if isinstance(content, bytes) else "w") as fh:
            fh.write(content)
        os.replace(path + temporary, path)
    except OSError:
        with contextlib.suppress(OSError):
            os.remove(path + temporary)
        raise


def write_divergence(run_dir: str, record: dict) -> None:
    """diverged.json (`host.stops.divergence`'s record), written whole or not at all (OSError;
    no temporary file is left)."""
    write_atomically(os.path.join(run_dir, DIVERGED_FILE), json.dumps(record, indent=1))


def divergence(run_dir: str) -> dict | None:
    """The run's diverged.json while the run has not trained past the step it names: no
    checkpoint at or after its first non-finite step (a resume of changed code that got
    beyond it made the record history). None otherwise, and for a file that cannot be read.
    A run's published results (no checkpoints) keep theirs."""
    try:
        with open(os.path.join(run_dir, DIVERGED_FILE)) as fh:
            record = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("first_nonfinite_step"), int):
        return None
    latest = latest_checkpoint(run_dir)
    return record if latest is None or latest < record["first_nonfinite_step"] else None


def _read_divergence(run_dir: str) -> dict:
    try:
        with open(os.path.join(run_dir, DIVERGED_FILE)) as fh:
            record = json.load(fh)
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def carried_on(run_dir: str) -> dict[str, dict]:
    """The runs (by `config.run_names` name) that met non-finite values and that the run trained
    on past them (on_divergence=continue), each with its first non-finite step, the quantities
    and the step of the chunk that found them; {} for none or a file that cannot be read."""
    runs = _read_divergence(run_dir).get("carried_on")
    if not isinstance(runs, dict):
        return {}
    return {name: info for name, info in runs.items() if isinstance(info, dict)
            and isinstance(info.get("first_nonfinite_step"), int)
            and isinstance(info.get("chunk_end_step"), int)}


def keep_carried_on(run_dir: str, step: int) -> dict[str, dict]:
    """For a resume from the checkpoint at `step`: the carried-on runs whose divergence that
    checkpoint already holds; the others (found after it: the resume trains through them
    again) leave diverged.json, and the file goes once nothing is left in it (OSError)."""
    record = _read_divergence(run_dir)
    runs = carried_on(run_dir)
    kept = {name: info for name, info in runs.items() if info["chunk_end_step"] <= step}
    if kept == runs:
        return kept
    stop = "first_nonfinite_step" in record  # its message is the stop's; a carry-on's goes
    if kept or stop:
        rest = {k: v for k, v in record.items() if k != "carried_on" and (stop or k != "message")}
        write_divergence(run_dir, {**rest, "carried_on": kept} if kept else rest)
    else:
        os.remove(os.path.join(run_dir, DIVERGED_FILE))
    return kept


def chosen_runs(cfg: Config, seed: int | None, point: dict[str, float],
                options: tuple[str, ...] = ()) -> list[int]:
    """Indices on the run axis of the runs with seed `seed` (None: any) at the grid points
    that `point` (a value for some swept keys) matches. `options` are the calling tool's own
    options: a key of `point` that no run can sweep is a mistyped one of them."""
    if seed is not None and not cfg.seed <= seed < cfg.seed + cfg.seeds:
        raise RunDirError(f"seed={seed} is not in this run (seeds {cfg.seed}.."
                          f"{cfg.seed + cfg.seeds - 1})")
    unknown = sorted(set(point) - set(cfg.sweep))
    if unknown and unknown[0] not in SWEEPABLE:
        near = difflib.get_close_matches(unknown[0], [*options, *SWEEPABLE], n=1)
        raise RunDirError(f"unknown option {unknown[0]!r}"
                          + (f", did you mean {near[0]}?" if near else "")
                          + (f" (options: {', '.join(options)}, or a swept key)" if options else ""))
    if unknown:
        raise RunDirError(f"{unknown[0]} is not swept in this run"
                          + (f" (swept: {', '.join(cfg.sweep)})" if cfg.sweep else ""))
    index = [i for i, (p, s) in enumerate(members(cfg)) if seed in (None, s)
             and all(math.isclose(p[k], v, rel_tol=1e-9) for k, v in point.items())]
    if not index:
        raise RunDirError("no grid point has "
                          + ", ".join(f"{k}={value_text(v)}" for k, v in point.items()))
    return index
