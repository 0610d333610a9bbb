"""What a run reports per evaluation: metrics.csv (its columns and rows), the TensorBoard
events with the same scalars, and the progress shown on the terminal or in a log."""

from __future__ import annotations

import collections
import contextlib
import csv
import dataclasses
import datetime
import json
import math
import os
import shlex
import socket
import sys
import threading
import time

import numpy as np

from catsac_jax import rundir
from catsac_jax.config import Config, ConfigError, grid, members, run_names, value_text
from catsac_jax.host.stops import RunStopped, first_line
from catsac_jax.rundir import METRICS_FILE, SUMMARY_FILE

# Columns every metrics.csv starts with, in this order (the public part of the format).
BASE_COLUMNS = (
    "step", "seed", "eval_return", "eval_return_std", "env_steps_per_s", "critic_loss",
    "actor_loss", "alpha_loss", "alpha_mean", "alpha_min", "alpha_max", "entropy",
    "target_entropy", "q_mean", "curiosity_mean", "curiosity_std", "curiosity_mu",
    "curiosity_sigma", "reward_mean", "train_return", "episodes",
)
TIMING_COLUMNS = ("env_steps_per_s",)  # the only columns that differ between identical runs


def columns(summary_names, table_size: int, num_levels: int, swept=()) -> list[str]:
    """BASE_COLUMNS (a sweep's keys right after `seed`), the other summary entries (the
    chunk's, without its divergence check), the level fractions and the table's temperatures."""
    extra = sorted(n for n in summary_names if n not in BASE_COLUMNS and n != "level_fraction")
    levels = [f"level_{k}" for k in range(-num_levels, num_levels + 1)]
    alphas = (["alpha_level_0"] if table_size == 1
              else [f"alpha_level_{k}" for k in range(-num_levels, num_levels + 1)])
    return list(BASE_COLUMNS[:2]) + list(swept) + list(BASE_COLUMNS[2:]) + extra + levels + alphas


def rows(cfg: Config, cols: list[str], num_levels: int, step: int, summary: dict, returns,
         table, stats, sps: float, diverged=()) -> list[dict]:
    """One chunk's rows, one per run in run-axis order, from the host copies of its summary,
    evaluation returns [runs, episodes], log-alpha table [runs, T] and curiosity (mu, sigma).
    The runs in `diverged` (indices: on_divergence=continue trains on past their non-finite
    values) have NaN in every column but the step, seed, grid point and speed."""
    out = []
    for i, (point, seed) in enumerate(members(cfg)):
        if i in diverged:
            kept = {"step": step, "seed": seed, **point, "env_steps_per_s": sps}
            out.append({c: kept.get(c, math.nan) for c in cols})
            continue
        row = {"step": step, "seed": seed, **point, "eval_return": float(np.mean(returns[i])),
               "eval_return_std": float(np.std(returns[i])), "env_steps_per_s": sps}
        for name, value in summary.items():
            if name == "level_fraction":
                for j, frac in enumerate(value[i]):
                    row[f"level_{j - num_levels}"] = float(frac)
            elif name in cols:
                row[name] = float(value[i])
        for j, la in enumerate(table[i]):
            level = 0 if table.shape[1] == 1 else j - num_levels
            row[f"alpha_level_{level}"] = float(np.exp(la))
        if stats is not None:
            row["curiosity_mu"], row["curiosity_sigma"] = float(stats[0][i]), float(stats[1][i])
        out.append({c: row.get(c, "") for c in cols})
    return out


def tags(cfg: Config) -> list[str]:
    """Each run's TensorBoard tag suffix (scalars are `<column>/<tag>`), in run-axis order."""
    return ["".join(f"{k}={value_text(v)}," for k, v in point.items()) + f"seed{seed}"
            for point, seed in members(cfg)]


def final_return(values) -> tuple[float | None, float | None, int]:
    """Mean, std and count of the finite returns among `values` (a diverged run's are NaN);
    (None, None, 0) where none is."""
    finite = [float(v) for v in values if math.isfinite(float(v))]
    return (float(np.mean(finite)), float(np.std(finite)), len(finite)) if finite else (None, None, 0)


def final_by_point(cfg: Config, rows: list[dict], step: int) -> list[dict]:
    """Each grid point's values with the mean and std over its seeds (those that did not
    diverge) of the return at `step`, and how many seeds that is."""
    out = []
    for point in grid(cfg):
        mean, std, count = final_return(r["eval_return"] for r in rows if r["step"] == step
                                        and all(r[k] == v for k, v in point.items()))
        out.append({**point, "final_eval_return_mean": mean, "final_eval_return_std": std,
                    "final_seeds": count})
    return out


def write_summary(cfg: Config, rows: list[dict], step: int, devices: int, compile_s: float,
                  wall_s: float, again: str, diverged: dict | None = None) -> None:
    """summary.json, whose presence marks a finished run (`again`: the arguments that resume
    the run, for the hint of a failed write; `diverged`: the runs trained on past non-finite
    values, by name, left out of the final returns)."""
    summary = {"step": step, "seeds": cfg.seeds, "devices": devices}
    if cfg.sweep:  # per grid point: a mean over different hyperparameters would mean nothing
        summary["points"] = final_by_point(cfg, rows, step)
    else:
        mean, std, count = final_return(r["eval_return"] for r in rows if int(r["step"]) == step)
        summary.update(final_eval_return_mean=mean, final_eval_return_std=std, final_seeds=count)
    if diverged:
        summary["diverged"] = {name: info["first_nonfinite_step"] for name, info in diverged.items()}
    summary.update(compile_s=compile_s, wall_s=wall_s)
    path = os.path.join(cfg.run_dir, SUMMARY_FILE)
    try:  # whole or not at all: its presence marks the run finished
        rundir.write_atomically(path, json.dumps(summary, indent=2))
    except OSError as err:
        raise RunStopped(f"the run is trained but {SUMMARY_FILE} could not be written "
                         f"({rundir.write_failure(path, err)}); the final checkpoint (step "
                         f"{step}) is intact: free space, then python -m catsac_jax.train "
                         f"{again} (it only writes the summary)", 1) from err


def _return_text(mean: float | None, std: float | None, count: int) -> str:
    if not count:
        return "eval_return nan (every seed diverged)"
    return f"eval_return {mean:.2f} +- {std:.2f} over {count} seed(s)"


def done_lines(cfg: Config, rows: list[dict], step: int, compile_s: float, wall_s: float,
               runs_text: str, drawable: bool, diverged: dict | None = None) -> list[str]:
    """What the command prints when a run has finished: its final return, each grid point's
    on a line of its own, the runs trained on past non-finite values (`diverged`, by name),
    and the commands to run next, each as it is accepted: render only for an env with
    something to draw (`drawable`), given a grid point of a sweep."""
    if cfg.sweep:
        outcome = runs_text
    else:
        outcome = _return_text(*final_return(r["eval_return"] for r in rows if int(r["step"]) == step))
    lines = [f"done: step {step}, {outcome}, compile {compile_s:.1f} s, wall {wall_s:.1f} s, "
             f"run_dir {cfg.run_dir}"]
    for point in final_by_point(cfg, rows, step) if cfg.sweep else []:
        values = ", ".join(f"{k}={value_text(point[k])}" for k in cfg.sweep)
        lines.append(f"  {values}: " + _return_text(point["final_eval_return_mean"],
                                                     point["final_eval_return_std"],
                                                     point["final_seeds"]))
    if diverged:
        lines.append("  diverged (NaN from then on, left out above): " + "; ".join(
            f"{name} from env step {info['first_nonfinite_step']}" for name, info in diverged.items())
            + f" ({rundir.DIVERGED_FILE})")
    where = shlex.quote(cfg.run_dir)
    # render draws one run: the first that did not diverge (the sweep's first point, seed)
    names = run_names(cfg)
    live = [(i, m) for i, m in enumerate(members(cfg)) if names[i] not in (diverged or {})]
    render = ""
    if drawable and live:
        index, (chosen, seed) = live[0]
        point = "".join(f" {key}={value_text(chosen[key])}" for key, values in cfg.sweep.items()
                        if len(values) > 1)
        point += f" seed={seed}" if seed != cfg.seed else ""
        which = "the first grid point" if index == 0 else names[index] if cfg.sweep else f"seed {seed}"
        render = (f", python -m catsac_jax.render {where}{point} format=gif "
                  f"(a video{f' of {which}' if point else ''})")
    lines.append(f"next: python -m catsac_jax.plot {where} (curves), python -m catsac_jax.evaluate "
                 f"{where} (100 episodes a policy){render}")
    return lines


SHOWN_POINTS = 4  # a progress line names every grid point up to this many, else the best and worst


def eval_text(cfg: Config, rows: list[dict]) -> str:
    """One evaluation's mean return for a progress line: over the seeds, and for a sweep per
    grid point (a mean over different hyperparameters would mean nothing)."""
    if not cfg.sweep:
        mean = final_return(r["eval_return"] for r in rows)[0]
        return "nan" if mean is None else f"{mean:.2f}"
    points = final_by_point(cfg, rows, rows[0]["step"])
    named = [(", ".join(f"{k}={value_text(p[k])}" for k in cfg.sweep), p["final_eval_return_mean"])
             for p in points if p["final_seeds"]]  # a point whose every seed diverged: none
    if len(named) > SHOWN_POINTS:
        ranked = sorted(named, key=lambda n: n[1])
        return (f"best {ranked[-1][0]}: {ranked[-1][1]:.2f}, worst {ranked[0][0]}: "
                f"{ranked[0][1]:.2f} (of {len(named)} grid points)")
    return "; ".join(f"{name}: {mean:.2f}" for name, mean in named)


TENSORBOARD_DIR = "tensorboard"
WANDB_ID_FILE = "wandb_id"  # the W&B run a resume continues


def check_wandb(cfg: Config) -> None:
    """ConfigError (one line) if W&B logging is asked for but wandb is not installed."""
    if not cfg.wandb_project:
        return
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ConfigError(f"wandb_project={cfg.wandb_project} needs wandb: pip install "
                          "'catsac_jax[wandb]' (or make install)") from None


def _wandb_run(run_dir: str, cfg: Config):
    """The W&B run of this run directory: created with a new id on first use (kept in
    `wandb_id`), continued by every resume. Offline mode (WANDB_MODE=offline) needs no network."""
    import uuid

    import wandb

    path = os.path.join(run_dir, WANDB_ID_FILE)
    if os.path.exists(path):
        with open(path) as fh:
            run_id = fh.read().strip()
    else:
        run_id = uuid.uuid4().hex[:12]
        rundir.write_atomically(path, run_id + "\n")  # a cut id would start another W&B run
    config = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    return wandb.init(project=cfg.wandb_project, id=run_id, resume="allow", dir=run_dir,
                      name=os.path.basename(os.path.abspath(run_dir)), config=config)


def _events_file(directory: str, step: int) -> tuple[str, str]:
    """(prefix, suffix) of a new events file that cannot be an existing one: tensorboardX names
    them by the second and the host only, and opening one truncates it."""
    os.makedirs(directory, exist_ok=True)
    prefix, stamp, host = os.path.join(directory, "events"), str(time.time())[:10], socket.gethostname()
    suffix, n = f".step{step}", 1
    while os.path.exists(f"{prefix}.out.tfevents.{stamp}.{host}{suffix}"):
        suffix, n = f".step{step}.{n}", n + 1
    return prefix, suffix


class MetricsLog:
    """metrics.csv and the TensorBoard events of one run (written by the lead process only).

    Opening rewrites metrics.csv with `kept` (the rows up to the checkpoint resumed from), so
    rows written after that checkpoint are trained again rather than duplicated; a resumed
    run's new events file starts with TensorBoard's purge marker for the same reason. Events
    are written in this thread (tensorboardX's own writer thread would swallow a failed write
    and then block), so a full disk stops the run like a failed metrics.csv write."""

    def __init__(self, run_dir: str, cfg: Config, cols: list[str], kept: list[dict], step: int,
                 resumed: bool, again: str):
        from tensorboardX import summary
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        self._event, self._scalar, self._summary = Event, summary.scalar, summary.Summary
        self.run_dir, self.cols, self.tags = run_dir, cols, tags(cfg)
        self.again = again  # the arguments that resume the run, for the hints
        self.first_value = 2 + len(cfg.sweep)  # columns before it: step, seed, swept keys
        self.file = self.tb = self.wandb = None
        self.failed = False  # set when the run stops by an error or a signal
        path = os.path.join(run_dir, METRICS_FILE)
        try:
            with open(path + ".tmp", "w", newline="") as fh:
                rewrite = csv.DictWriter(fh, fieldnames=cols)
                rewrite.writeheader()
                rewrite.writerows(kept)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(path + ".tmp", path)
            self.tb = EventsWriter(*_events_file(os.path.join(run_dir, TENSORBOARD_DIR), step))
            if resumed:  # TensorBoard hides the earlier files' events after `step`
                self.tb.write_event(Event(step=step + 1, wall_time=time.time(),
                                          session_log=SessionLog(status=SessionLog.START)))
            self.tb.flush()
            self.file = open(path, "a", newline="")
        except OSError as err:
            self.close()
            with contextlib.suppress(OSError):  # a full disk: no half copy left beside it
                os.remove(path + ".tmp")
            raise self._failed(err, step) from err
        if cfg.wandb_project:
            try:
                self.wandb = _wandb_run(run_dir, cfg)
            except Exception as err:  # wandb raises its own types (login, network, usage)
                self.close()
                raise RunStopped(f"Weights & Biases could not start ({first_line(err)}); the "
                                 f"run directory is intact: fix that (or set WANDB_MODE=offline), "
                                 f"then python -m catsac_jax.train {again}", 1) from None
        self.writer = csv.DictWriter(self.file, fieldnames=cols)

    def _failed(self, err: OSError, latest) -> RunStopped:
        why = (rundir.write_failure(getattr(err, "filename", None) or self.run_dir, err)
               if rundir.disk_is_full(err) else first_line(err))
        return RunStopped(f"the metrics could not be written ({why}); the checkpoint at step "
                          f"{latest} and the rows up to it are intact: free space, then "
                          f"python -m catsac_jax.train {self.again}", 1)

    def append(self, new_rows: list[dict], step: int, checkpoints) -> None:
        """A chunk's rows in metrics.csv and TensorBoard, on disk (fsynced) before anything
        depends on them; RunStopped (exit 1) if either cannot be written."""
        scalars = {f"{name}/{tag}": row[name] for row, tag in zip(new_rows, self.tags, strict=True)
                   for name in self.cols[self.first_value:]
                   if row[name] != "" and math.isfinite(row[name])}
        # tensorboardX's scalar() cleans the tags (TensorBoard allows no "=" or ",")
        values = [value for tag, x in scalars.items() for value in self._scalar(tag, x).value]
        try:
            self.writer.writerows(new_rows)
            self.file.flush()
            os.fsync(self.file.fileno())
            self.tb.write_event(self._event(step=step, wall_time=time.time(),
                                            summary=self._summary(value=values)))
            self.tb.flush()
        except OSError as err:
            raise self._failed(err, checkpoints.latest()) from err
        if self.wandb is not None:  # the same scalars, with W&B's tags uncleaned
            self.wandb.log(scalars, step=step)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.finish(exit_code=1 if self.failed else 0)
        for closing in (self.tb, self.file):
            if closing is not None:
                try:
                    closing.close()
                except OSError:  # a full disk: the rows that matter were fsynced or refused
                    pass


class Progress:
    """A tqdm bar on a terminal; one plain line per chunk otherwise (logs, CI). The plain
    line's ETA uses the rate of the last RATE_WINDOW chunks (evaluations included), as tqdm's
    bar does: the whole run's average would count the fast random phase far too long."""

    RATE_WINDOW = 5

    def __init__(self, total: int, initial: int, enabled: bool, clock=time.time):
        self.enabled = enabled
        self.bar = None
        self.clock = clock
        self.total = total
        self.recent = collections.deque([(clock(), initial)], maxlen=self.RATE_WINDOW + 1)
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def eta_seconds(self) -> float:
        (t0, step0), (t1, step1) = self.recent[0], self.recent[-1]
        return (self.total - step1) * (t1 - t0) / max(step1 - step0, 1)

    def update(self, step: int, steps: int, sps: float, evaluation: str) -> None:
        """`evaluation`: the mean return as `eval_text` puts it."""
        self.recent.append((self.clock(), step))
        try:
            if self.bar is not None:
                self.bar.update(steps)
                self.bar.set_postfix_str(f"sps={sps:.0f}, eval_return {evaluation}")
            elif self.enabled:
                eta = datetime.timedelta(seconds=int(self.eta_seconds()))
                print(f"step {step}/{self.total}  eval_return {evaluation}  env-steps/s "
                      f"{sps:.0f}  ETA {eta}", flush=True)
        except OSError:  # the terminal is gone (EIO after a hang-up) or the log's disk is full:
            self.mute()  # the progress is not worth the run; metrics.csv still has every row

    def warn(self, text: str) -> None:
        """A `warning:` line on stderr that leaves the bar whole; shown also where progress is
        not (a warning is not progress)."""
        try:
            if self.bar is not None:
                self.bar.write(f"warning: {text}", file=sys.stderr)
            else:
                print(f"warning: {text}", file=sys.stderr, flush=True)
        except OSError:  # as in update: the terminal or the log's disk is gone
            self.mute()

    def mute(self) -> None:
        self.bar, self.enabled = None, False

    def close(self) -> None:
        try:
            if self.bar is not None:
                self.bar.close()
        except OSError:
            self.mute()


class Phase:
    """A stretch with nothing else to show (compiling): a line as it starts and one with its
    time as it ends; on a terminal a tqdm line whose clock runs meanwhile, as the training's
    bar will after it."""

    def __init__(self, what: str, done: str, enabled: bool = True):
        self.what, self.done, self.enabled = what, done, enabled
        self.bar, self.seconds = None, 0.0
        self._stop = threading.Event()

    def __enter__(self):
        self.start = time.time()
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(desc=self.what, bar_format="{desc} {elapsed}")
            self._clock = threading.Thread(target=self._tick, daemon=True)
            self._clock.start()
        elif self.enabled:
            print(f"{self.what} ...", flush=True)
        return self

    def _tick(self):
        while not self._stop.wait(0.5):
            self.bar.refresh()

    def __exit__(self, exc_type, *exc_info):
        self.seconds = time.time() - self.start
        if self.bar is not None:
            self._stop.set()
            self._clock.join()
            self.bar.close()
        if self.enabled and exc_type is None:
            print(f"{self.done} in {self.seconds:.1f} s", flush=True)
