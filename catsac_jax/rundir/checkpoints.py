"""Checkpoints of the whole TrainState, written and read in one place: the trainer's writer
and full restore, and the partial restore of chosen leaves (the actor's, for `render`,
`policy` and `evaluate`).

A checkpoint stores the state as a flat {leaf name: array} dict (`leaf_name`), so that a
reader needs no TrainState to find a leaf. Orbax refuses zero-size arrays (MJX keeps some,
e.g. `act` of models without activations): they are left out and rebuilt from the shapes.
Each write is atomic (orbax renames a finished temporary directory to the step number).
"""

from __future__ import annotations

import contextlib
import glob
import json
import logging
import math
import os
import re
import shutil
import sys
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from catsac_jax import rundir
from catsac_jax.config import run_names, runs_text
from catsac_jax.host.stops import RunStopped, first_line

KEPT = 3  # the newest checkpoints kept on disk
ACTOR_PREFIX = "learner.actor.params."
# Written into each checkpoint after orbax has finished it: {relative path: [size, crc32]} of
# its files, so that one cut short or removed by a failing filesystem is found before a
# resume reads it (orbax itself would fail half-way through the read, or not at all).
FILES = "catsac_files.json"


def leaf_name(path) -> str:
    """A TrainState leaf path's name, e.g. learner.actor.params.params.MLP_0.Dense_0.kernel."""
    return re.sub(r"[^A-Za-z0-9_]+", ".", jax.tree_util.keystr(path)).strip(".")


def _files(step_dir: str) -> list[str]:
    found = []
    for root, _, names in os.walk(step_dir):
        found += [os.path.relpath(os.path.join(root, n), step_dir) for n in names]
    return sorted(f for f in found if f != FILES)


def _crc32(path: str) -> int:
    crc = 0
    with open(path, "rb") as fh:
        while block := fh.read(1 << 22):
            crc = zlib.crc32(block, crc)
    return crc


def write_file_list(step_dir: str) -> None:
    listing = {f: [os.path.getsize(os.path.join(step_dir, f)), _crc32(os.path.join(step_dir, f))]
               for f in _files(step_dir)}
    rundir.write_atomically(os.path.join(step_dir, FILES), json.dumps(listing))


def damage(step_dir: str) -> str | None:
    """Why the checkpoint in `step_dir` cannot be trusted by the file list written with it (a
    file missing, cut short or changed), or None. One without a list (written by an older
    version, or killed between the checkpoint and its list) is checked by reading it."""
    path = os.path.join(step_dir, FILES)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as fh:
            listing = {str(name): (int(size), int(crc)) for name, (size, crc) in json.load(fh).items()}
        if not listing:
            raise ValueError("no files listed")
    except (OSError, ValueError, TypeError, AttributeError) as err:
        return f"its file list {FILES} cannot be read ({first_line(err)})"
    for name, (size, crc) in listing.items():
        file = os.path.join(step_dir, name)
        if not os.path.isfile(file):
            return f"{name} is missing"
        if os.path.getsize(file) != size:
            return f"{name} has {os.path.getsize(file)} bytes, {size} when written"
        if _crc32(file) != crc:
            return f"{name} has changed since it was written (checksum)"
    return None


@contextlib.contextmanager
def _orbax_quiet():
    """Orbax warns of a metadata file we never write whenever a checkpoint is read directly."""
    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.ERROR)
    try:
        yield
    finally:
        absl.setLevel(level)


def stored_arrays(step_dir: str) -> dict:
    """{leaf name: (shape, dtype)} of the checkpoint's arrays, from its metadata alone;
    ValueError with one line if that cannot be read."""
    import orbax.checkpoint as ocp

    try:
        with _orbax_quiet():
            # orbax reads no metadata from a relative path (it returns None)
            path = os.path.join(os.path.abspath(step_dir), "default")
            metadata = ocp.PyTreeCheckpointer().metadata(path)
        tree = getattr(metadata, "item_metadata", metadata)
        return {name: (tuple(m.shape), np.dtype(m.dtype)) for name, m in tree.items()}
    except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
        raise ValueError(f"its metadata cannot be read ({first_line(err)})") from None


def mismatch(stored: dict, abstract_state) -> str | None:
    """How `stored_arrays` differ from the state a config builds (a config.yaml edited to
    other sizes), or None."""
    wanted = {n: (tuple(x.shape), np.dtype(x.dtype)) for n, x in _named_leaves(abstract_state).items()}
    for name in sorted(set(stored) ^ set(wanted)):
        return f"the checkpoint {'lacks' if name in wanted else 'has an extra'} array {name}"
    for name in sorted(wanted):
        if stored[name] != wanted[name]:
            (shape, dtype), (want_shape, want_dtype) = stored[name], wanted[name]
            return (f"{name} is {dtype}{list(shape)} in the checkpoint but {want_dtype}"
                    f"{list(want_shape)} in this config")
    return None


def _named_leaves(tree) -> dict:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {leaf_name(path): leaf for path, leaf in leaves if math.prod(leaf.shape) > 0}


# A checkpoint is written only where the disk has room for its predecessor's size (the
# buffer fills: a checkpoint grows) times this, plus SPACE_SLACK: a write that fills the disk
# fails in orbax's writer threads, slowly and noisily. The first of a run has no predecessor
# to go by (its compressed size is far below the state's): it is written into the run's
# staging directory, which a failure removes.
SPACE_FACTOR = 1.1
SPACE_SLACK = 64 * 2**10
TEMP_SUFFIX = ".orbax-checkpoint-tmp"  # orbax's name for a checkpoint being written


def directory_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(root, n)) for root, _, names in os.walk(path)
               for n in names)


WRITER_LOGS = ("absl", "asyncio", "orbax")


def _loop_closed(value) -> bool:
    return isinstance(value, RuntimeError) and "Event loop is closed" in str(value)


def _event_loop_closed(kind, value, tb, previous=sys.excepthook) -> None:
    if not _loop_closed(value):
        previous(kind, value, tb)


def _event_loop_closed_unraisable(unraisable, previous=sys.unraisablehook) -> None:
    if not _loop_closed(unraisable.exc_value):
        previous(unraisable)


@contextlib.contextmanager
def _quiet_writers():
    """A failing write makes orbax's writer threads and tensorstore's callbacks fail over and
    over, during the write and for a while after it (ERROR log lines; tracebacks of "Event
    loop is closed" printed through sys.excepthook or sys.unraisablehook): the run says what
    happened in one line, so they stay off stderr while a checkpoint is written, and for good
    once one failed."""
    levels = {name: logging.getLogger(name).level for name in WRITER_LOGS}
    hooks = sys.excepthook, sys.unraisablehook
    for name in WRITER_LOGS:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    sys.excepthook, sys.unraisablehook = _event_loop_closed, _event_loop_closed_unraisable
    failed = True
    try:
        yield
        failed = False
    finally:
        if not failed:
            for name, level in levels.items():
                logging.getLogger(name).setLevel(level)
            sys.excepthook, sys.unraisablehook = hooks


class Checkpoints:
    """The checkpoints/ directory of one run: save, restore, the latest step."""

    def __init__(self, directory: str):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=KEPT, enable_async_checkpointing=False),
        )

    def latest(self) -> int | None:
        """Read from disk, so it stays right after a failed write."""
        return rundir.latest_checkpoint(os.path.dirname(self.directory))

    def save(self, step: int, state, again: str) -> None:
        """Write the state at `step`; RunStopped (exit 1) if there is no room for it on the
        disk (nothing is written then) or the write fails (orbax's temporary directory is
        removed). Either way the newest intact checkpoint is left as it was."""
        previous = self.latest()
        kept = (f"the checkpoint at step {previous} is intact" if previous is not None
                else "nothing of the run was written")
        if previous is not None:
            needed = (SPACE_FACTOR * directory_bytes(os.path.join(self.directory, str(previous)))
                      + SPACE_SLACK)
            free = rundir.free_bytes(self.directory)
            if free is not None and free < needed:
                raise RunStopped(
                    f"no space for the checkpoint at step {step}: the disk holding "
                    f"{self.directory} has {rundir.size_text(free)} free and it needs about "
                    f"{rundir.size_text(needed)}; {kept}: free space, then python -m catsac_jax.train "
                    f"{again}", 1)
        try:
            with _quiet_writers():
                self.manager.save(step, args=self._ocp.args.StandardSave(_named_leaves(state)),
                                  force=True)
                self.manager.wait_until_finished()
                if jax.process_index() == 0:  # once every process's shards are in (orbax's commit)
                    write_file_list(os.path.join(self.directory, str(step)))
        except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
            for temporary in glob.glob(os.path.join(self.directory, f"*{TEMP_SUFFIX}*")):
                shutil.rmtree(temporary, ignore_errors=True)
            if rundir.disk_is_full(err):
                why = rundir.write_failure(self.directory, err)
            else:
                why = first_line(err)
            raise RunStopped(
                f"the checkpoint at step {step} could not be written ({why}); {kept}: free "
                f"space or fix permissions, then python -m catsac_jax.train {again}", 1) from err

    def restore(self, step: int, abstract_state):
        """The checkpoint at `step`, each leaf placed as its abstract leaf's sharding says (the
        run's devices, which may differ from those of the run that wrote it)."""
        restored = self.manager.restore(
            step, args=self._ocp.args.StandardRestore(_named_leaves(abstract_state)))
        leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
        out = []
        for path, leaf in leaves:
            name = leaf_name(path)
            out.append(restored[name] if name in restored
                       else jax.device_put(jnp.zeros(leaf.shape, leaf.dtype), leaf.sharding))
        return jax.tree_util.tree_unflatten(treedef, out)

    def close(self) -> None:
        self.manager.close()


def load_leaves(run_dir: str, prefixes: tuple[str, ...], step: int | None = None) -> tuple[dict, int]:
    """({leaf name: array over the run axis} of the leaves whose names start with one of
    `prefixes`, checkpoint step) from the checkpoint at `step` (default: the latest), reading
    only those leaves (a partial restore: never the replay buffers). RunDirError (one line) for
    a step with no checkpoint or a damaged one."""
    import orbax.checkpoint as ocp

    steps = rundir.checkpoint_steps(run_dir)
    if not steps:
        raise rundir.RunDirError(f"{run_dir} has no complete checkpoint")
    step = steps[0] if step is None else step
    if step not in steps:
        raise rundir.RunDirError(f"step={step} has no checkpoint in {run_dir} (kept: "
                                 f"{', '.join(str(s) for s in sorted(steps))})")
    step_dir = os.path.join(os.path.abspath(run_dir), rundir.CHECKPOINT_DIR, str(step))
    why = damage(step_dir)
    if why is None:
        try:
            stored = stored_arrays(step_dir)
        except ValueError as err:  # one line already
            stored, why = {}, str(err)
    if why is None:
        try:
            names = [n for n in stored if n.startswith(prefixes)]
            item = {n: np.zeros(*stored[n]) for n in names}
            with _orbax_quiet():
                restored = ocp.PyTreeCheckpointer().restore(
                    os.path.join(step_dir, "default"), args=ocp.args.PyTreeRestore(
                        item=item, partial_restore=True,
                        restore_args={n: ocp.RestoreArgs(restore_type=np.ndarray) for n in names}))
        except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
            why = first_line(err)
    if why is not None:
        older = [s for s in steps if s < step]
        hint = f"; step={older[0]} reads the newest older one kept" if older else ""
        raise rundir.RunDirError(f"the checkpoint at step {step} of {run_dir} is damaged: "
                                 f"{why}{hint}")
    return restored, step


def load_actor(run_dir: str, index: int, step: int | None = None, cfg=None):
    """(actor params of run `index` on the run axis, checkpoint step) from the checkpoint at
    `step` (default: the latest), reading only the actor's leaves. Given the run's config,
    a policy not to use (`unusable`) is refused (NonFinitePolicy)."""
    restored, step = load_leaves(run_dir, (ACTOR_PREFIX,), step)
    if cfg is not None and unusable(run_dir, cfg, restored, [index], step):
        raise nonfinite_policy(run_dir, [run_names(cfg)[index]], step)
    return actor_params(restored, index), step


def unusable(run_dir: str, cfg, leaves: dict, index: list[int], step: int) -> list[int]:
    """Of the runs `index` (on the run axis), the positions of those whose policy at the
    checkpoint `step` is not one to use: its actor holds NaN/Inf, or diverged.json names the
    run as trained on past its divergence by then (its actor may still be finite where the
    NaN was elsewhere, e.g. in a critic)."""
    names = run_names(cfg)
    carried = {name for name, info in rundir.carried_on(run_dir).items()
               if info["chunk_end_step"] <= step}
    finite = np.ones(len(index), bool)
    for name, value in leaves.items():
        if name.startswith(ACTOR_PREFIX):
            values = np.asarray(value[np.asarray(index)], np.float32)
            finite &= np.isfinite(values.reshape(len(index), -1)).all(axis=1)
    return [j for j, i in enumerate(index) if not finite[j] or names[i] in carried]


class NonFinitePolicy(rundir.RunDirError):
    """A policy not to use: its run was trained on past its divergence."""


def nonfinite_policy(run_dir: str, names: list[str], step: int) -> NonFinitePolicy:
    """The refusal of such policies (`names`: the runs'), as one line."""
    return NonFinitePolicy(
        f"{runs_text(names)} of {run_dir} diverged and trained on past it ({rundir.DIVERGED_FILE}): "
        f"its policy at step {step} is not one to use; choose another seed or grid point")


def actor_params(leaves: dict, index: int | slice | np.ndarray) -> dict:
    """The actor's parameter tree of run(s) `index` from `load_leaves`' flat leaves."""
    params: dict = {}
    for name, value in leaves.items():  # learner.actor.params.params.MLP_0.Dense_0.kernel
        if not name.startswith(ACTOR_PREFIX):
            continue
        node = params
        *parents, leaf = name[len(ACTOR_PREFIX):].split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value[index]
    return params
