"""Checkpoints of the whole TrainState, written and read in one place: the trainer's writer
and full restore, and the actor-only partial restore that `render` uses.

A checkpoint stores the state as a flat {leaf name: array} dict (`leaf_name`), so that a
reader needs no TrainState to find a leaf. Orbax refuses zero-size arrays (MJX keeps some,
e.g. `act` of models without activations): they are left out and rebuilt from the shapes.
Each write is atomic (orbax renames a finished temporary directory to the step number).
"""

from __future__ import annotations

import logging
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np

from catsac_jax import rundir
from catsac_jax.stops import RunStopped, first_line

KEPT = 3  # the newest checkpoints kept on disk
ACTOR_PREFIX = "learner.actor.params."


def leaf_name(path) -> str:
    """A TrainState leaf path's name, e.g. learner.actor.params.params.MLP_0.Dense_0.kernel."""
    return re.sub(r"[^A-Za-z0-9_]+", ".", jax.tree_util.keystr(path)).strip(".")


def _named_leaves(tree) -> dict:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {leaf_name(path): leaf for path, leaf in leaves if math.prod(leaf.shape) > 0}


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

    def save(self, step: int, state, run_dir: str) -> None:
        """Write the state at `step`; RunStopped (exit 1) if the write fails."""
        try:
            self.manager.save(step, args=self._ocp.args.StandardSave(_named_leaves(state)),
                              force=True)
            self.manager.wait_until_finished()
        except Exception as err:  # orbax and tensorstore wrap the OSError in their own types
            raise RunStopped(
                f"the checkpoint at step {step} could not be written ({first_line(err)}); the "
                f"previous one (step {self.latest()}) is intact: free space or fix "
                f"permissions, then resume={run_dir}", 1) from err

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


def load_actor(run_dir: str, index: int):
    """(actor params of run `index` on the run axis, checkpoint step) from the latest
    checkpoint, reading only the actor's leaves (never the replay buffers)."""
    import orbax.checkpoint as ocp

    logging.getLogger("absl").setLevel(logging.ERROR)  # orbax warns of a metadata file we never write

    step = rundir.latest_checkpoint(run_dir)
    if step is None:
        raise rundir.RunDirError(f"{run_dir} has no complete checkpoint")
    path = os.path.join(os.path.abspath(run_dir), rundir.CHECKPOINT_DIR, str(step), "default")
    checkpointer = ocp.PyTreeCheckpointer()
    metadata = checkpointer.metadata(path)
    tree = getattr(metadata, "item_metadata", metadata)
    names = [n for n in tree.keys() if n.startswith(ACTOR_PREFIX)]
    item = {n: np.zeros(tree[n].shape, tree[n].dtype) for n in names}
    restored = checkpointer.restore(path, args=ocp.args.PyTreeRestore(
        item=item, restore_args={n: ocp.RestoreArgs(restore_type=np.ndarray) for n in names},
        partial_restore=True))
    params: dict = {}
    for name, value in restored.items():  # learner.actor.params.params.MLP_0.Dense_0.kernel
        node = params
        *parents, leaf = name[len(ACTOR_PREFIX):].split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value[index]
    return params, step
