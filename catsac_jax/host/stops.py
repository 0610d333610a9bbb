"""How a run stops early with everything up to its last checkpoint kept: `RunStopped` (and its
exit code), SIGINT / SIGTERM / SIGHUP handling, and the message for non-finite values
(divergence)."""

from __future__ import annotations

import os
import shlex
import signal
import stat
import sys
import threading

import numpy as np

from catsac_jax.config import runs_text


class RunStopped(Exception):
    """The run stopped before `total_steps` with everything up to its last checkpoint kept.
    `exit_code` is the command line's: 1 for divergence or a failed write, 128 + the signal
    number for an interrupt."""

    def __init__(self, message: str, exit_code: int, before_start: bool = False):
        super().__init__(message)
        self.exit_code = exit_code
        self.before_start = before_start  # nothing written; work may go on in a worker thread


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP (a closed terminal or ssh connection) while active; SIGHUP
    only where it is not ignored (`nohup` ignores it: such a run goes on as before). Until
    `start()` (building, compiling, restoring: nothing written yet) a signal stops the run at
    once, raising RunStopped (`before_start`) wherever the main thread is; long native calls
    run in `interruptible` so that it is never stuck inside one. After `start()` a signal
    asks the host loop to stop after the current chunk, which then checkpoints (from the
    start with `at_once=False`: several processes). A second SIGINT or SIGTERM acts as usual
    (kills); a second SIGHUP is the same hang-up again and is ignored."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self, resume: str | None = None, at_once: bool = True):
        self.received: int | None = None
        self.started = not at_once  # without at_once, every signal waits for a chunk's end
        self.resume = resume
        self._previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # only it may set handlers
            # SIGHUP ignored is `nohup`'s request; an ignored SIGINT is only inherited (a
            # parent that ignores Ctrl-C), and Ctrl-C must still stop the run
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS
                              if sig != signal.SIGHUP or signal.getsignal(sig) is not signal.SIG_IGN}
        return self

    def start(self) -> None:
        """From here on the run writes: a signal waits for the end of the current chunk."""
        self.started = True

    def _handle(self, signum, frame):
        if signum == signal.SIGHUP:
            detach_from_closed_terminal()
            # One hang-up arrives more than once (the kernel signals the terminal's foreground
            # process group, the shell its jobs): it never kills, whatever came first.
            signal.signal(signum, signal.SIG_IGN)
            if self.received is not None:
                return
        else:
            signal.signal(signum, signal.SIG_DFL)
        self.received = signum
        name = signal.Signals(signum).name
        if not self.started:
            # The same command: a resume's own total_steps= etc. are not recorded yet.
            how = (f"{'the run directory is as it was' if self.resume else 'nothing was written'}; "
                   "start it again with the same command")
            raise RunStopped(f"{name} before the run started: {how}", 128 + signum,
                             before_start=True)
        try:
            again = "" if signum == signal.SIGHUP else " (send it again to kill at once)"
            print(f"{name}: stopping after the current chunk with a checkpoint{again}",
                  file=sys.stderr, flush=True)
        except (OSError, RuntimeError):  # nowhere left to say it (or a print the main thread
            pass  # is in, re-entered): the checkpoint and the exit code still come

    def __exit__(self, *exc_info):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def detach_from_closed_terminal() -> None:
    """After SIGHUP the terminal is gone and a write to it fails (EIO), which would stop the
    run before its checkpoint: standard output and error that were the terminal now go to
    /dev/null (files and pipes they were redirected to are kept). A hung-up terminal no
    longer answers isatty(), so any character device counts as one."""
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        for stream in (sys.stdout, sys.stderr):
            try:
                fd = stream.fileno()
                if stat.S_ISCHR(os.fstat(fd).st_mode):
                    # No flush: this runs in a signal handler, and a flush there re-entering
                    # a print the main thread is in raises RuntimeError. What is buffered
                    # goes to /dev/null with the rest.
                    os.dup2(null, fd)
            except (OSError, ValueError, AttributeError):  # closed, or not a real file
                continue
    finally:
        os.close(null)


def interruptible(fn, *args):
    """`fn(*args)` in a worker thread while the main thread waits in short slices: a signal
    handler runs only in the main thread between bytecodes, so a handler that stops the run
    must not wait for a native call (XLA compiling, a checkpoint read) to return. If the wait
    is interrupted, the worker is left to finish in the background (nothing it does writes)."""
    outcome = {}

    def work():
        try:
            outcome["value"] = fn(*args)
        except BaseException as err:  # re-raised in the caller's thread
            outcome["error"] = err

    worker = threading.Thread(target=work, name=getattr(fn, "__name__", "work"), daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.05)
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def interrupted(signum: int, step: int, again: str) -> RunStopped:
    """`again`: the arguments that resume the run (`lifecycle.resume_words`)."""
    name = signal.Signals(signum).name
    return RunStopped(f"{name} at step {step}: checkpoint saved; continue with "
                      f"python -m catsac_jax.train {again}", 128 + signum)


def resume_arg(run_dir: str) -> str:
    """`resume=<run_dir>` as a shell word: every hint's command runs as printed, also for a
    path with spaces or quotes."""
    return f"resume={shlex.quote(run_dir)}"


def first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


def divergence(nonfinite: dict, names: list[str], step: int, last_checkpoint: int,
               run_dir: str, carried_on=(), again: str | None = None) -> dict | None:
    """The record of the non-finite quantities of a chunk (the run directory's diverged.json,
    its "message" the line the run stops with), or None if all were finite; `nonfinite` maps
    each quantity to the first bad env step per run (-1: none), `names` are the runs' names
    (`config.run_names`). Runs in `carried_on` (indices of runs that diverged before and that
    on_divergence=continue trains on past it) are left out. Given `again` (the arguments
    that resume the run), the message offers on_divergence=continue where runs are left."""
    bad = sorted({int(i) for steps in nonfinite.values() for i in np.flatnonzero(steps >= 0)}
                 - {int(i) for i in carried_on})
    if not bad:
        return None
    by_run = {names[i]: {"first_nonfinite_step": min(int(s[i]) for s in nonfinite.values() if s[i] >= 0),
                         "quantities": {q: int(s[i]) for q, s in nonfinite.items() if s[i] >= 0},
                         "chunk_end_step": step} for i in bad}
    first = {}
    for run in by_run.values():
        for q, s in run["quantities"].items():
            first[q] = min(first.get(q, s), s)
    what = ", ".join(f"{name} (step {s})" for name, s in sorted(first.items(), key=lambda kv: kv[1]))
    where = runs_text([names[i] for i in bad])
    left = len(names) - len(bad) - len(set(carried_on))
    # Not "resume to go on": a run is deterministic on a CPU, so the same code would meet the
    # same values again.
    carry = (f", or python -m catsac_jax.train {again} on_divergence=continue trains the "
             f"{'other' if left == 1 else f'{left} others'} on" if again and left else "")
    message = (f"non-finite values in {where} from env step {min(first.values())}: {what}; "
               f"the chunk ending at step {step} was not saved; "
               f"metrics.csv and the checkpoint at step {last_checkpoint} are intact "
               f"(python -m catsac_jax.plot {shlex.quote(run_dir)} reads them), and on a CPU a "
               f"resume of the same code repeats this: other settings need a new run{carry}")
    return {"message": message, "first_nonfinite_step": min(first.values()),
            "runs": [names[i] for i in bad], "where": where, "quantities": first,
            "chunk_end_step": step, "checkpoint_step": last_checkpoint, "by_run": by_run}


def carried_on_warning(record: dict, step: int) -> str:
    """The warning of on_divergence=continue for a chunk's `divergence` record: the runs it
    names are NaN from the chunk ending at `step` on, the others go on."""
    what = ", ".join(f"{name} (step {s})" for name, s in
                     sorted(record["quantities"].items(), key=lambda kv: kv[1]))
    whose = "its" if len(record["runs"]) == 1 else "their"
    return (f"non-finite values in {record['where']} from env step "
            f"{record['first_nonfinite_step']}: {what}; {whose} metrics are NaN from step {step} "
            "on (diverged.json) and the other runs train on (on_divergence=continue)")
