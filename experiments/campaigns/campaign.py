"""The campaign engine: a resumable runner of a list of training programs (`Task`s), shared by
the Brax Table 1 campaign (mujoco_campaign.py), the ablations (ablations_campaign.py), the
Gymnasium Table 1 campaign (gym_campaign.py) and the sim-to-sim re-runs
(sim_to_sim_campaign.py), each of which is its list of runs and its paths.

What it does for each task, in order: skips it if its results are already copied; resumes
its run directory if one exists, else starts it (`python -m catsac_jax.train`, in the
catsac_jax/ of a pinned commit where the run names one); after every training segment
copies config.yaml, metrics.csv, summary.json and campaign.json (each segment's command, git
commit, machine, wall time and exit code) into the results, never the checkpoints, and once
the run is finished each seed's final policy (seed<k>.policy, `python -m catsac_jax.policy`:
the actor alone, ~0.3 MB at 2x256, for evaluating it later elsewhere); runs the
campaign's reports after each finished program and, with --commit, commits them all. Ctrl-C,
SIGTERM or a closed terminal (SIGHUP, unless ignored as under `nohup`) stops the running trainer
at the end of its chunk with a checkpoint, records the segment and exits 130 / 143 / 129;
--finish-by starts only what its estimates say fits and stops the running program at
that time. One campaign runs at a time (`LOCK`). Brax's SAC runs (`BraxRun`) cannot resume:
a stopped one starts again, its seeds at once, one process each (`brax_worker`).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import fcntl
import io
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from importlib import metadata

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from catsac_jax.host.stops import detach_from_closed_terminal  # no JAX
from experiments import machine

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CAMPAIGN_FILE = "campaign.json"
# Held while a campaign runs, so that a second one (this one again, or the ablations) cannot
# share the two cores with it: both commands use LOCK; a Campaign made without a lock path
# (tests) uses the parent of its run directories.
LOCK_FILE = "campaign.lock"
LOCK = os.environ.get("CATSAC_CAMPAIGN_LOCK",
                      os.path.join(os.path.expanduser("~"), "catsac_runs", LOCK_FILE))
RESULT_FILES = ("config.yaml", "metrics.csv", "summary.json")
# Written by the campaign beside a program's results when its trainer stopped on non-finite
# values: resuming would diverge again (a run is deterministic), so the program counts as done.
DIVERGED_FILE = "diverged.json"  # the trainer's name for its own record, merged into this one
DIVERGED_SAID = "non-finite values in "  # in the trainer's one-line message (catsac_jax.host.stops)
POLICIES_DIR = "campaign-policies"  # a finished run's final policies (seed<k>.policy), published
ANALYSES_DIR = "campaign-analyses"  # each stage's analyses of its checkpoint (<name>-<step>.csv)
# The estimates' rates are of a program of this many runs (a program of 4 runs takes twice as
# long per env step).
RATE_RUNS = 2


@dataclass(frozen=True)
class Run:
    """One of our programs (`python -m catsac_jax.train`); `keys` are its command-line keys
    but run_dir and total_steps."""

    name: str
    keys: tuple[str, ...]
    total_steps: int
    kind: str = "ours"
    code: str = ""  # a commit whose catsac_jax/ trains this run ("": the campaign's checkout)


@dataclass(frozen=True)
class BraxRun:
    """Brax's own SAC trainer (`brax.training.agents.sac.train`), one process per seed."""

    name: str
    env: str
    seeds: tuple[int, ...]
    total_steps: int
    kind: str = "brax"


@dataclass(frozen=True)
class Task:
    """Train `run` up to env step `until` (a run may be trained in stages)."""

    run: Run | BraxRun
    until: int

# Seconds of wall time per env step of a whole 2-seed program (evaluations and checkpoints
# included) when no finished run of the kind says better: rough figures from the first
# halfcheetah chunks here (2026-12-13, a slow day: 22 env-steps/s per seed with 4 seeds).
DEFAULT_S_PER_STEP = {"sac": 0.028, "catsac": 0.034, "brax": 0.02}


# The campaigns whose finished runs the estimates fall back on: (results directory, tasks) each.
Reference = tuple[tuple[str, list[Task]], ...]


# ---------------------------------------------------------------- what is where

def results_dir(results: str, run) -> str:
    return os.path.join(results, "runs", run.name)


def _read_json(path: str) -> dict | None:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def result_step(results: str, run) -> int:
    """Env steps per seed of the run's copied results (0 if none)."""
    summary = _read_json(os.path.join(results_dir(results, run), "summary.json"))
    return int(summary["step"]) if summary else 0


def stage_done(results: str, runs: str, task: Task) -> bool:
    """Whether `task` needs no training: its results reach `task.until`, and the run is either
    finished or still has its run directory. A staged run's directory gone (a new machine)
    with the run unfinished starts again from 0, so its earlier stages are done again too:
    the results of a run must all come from one run directory (each stage's analyses
    included, which the directory holds)."""
    run = task.run
    if diverged(results, run):
        return True
    step = result_step(results, run)
    if step < task.until:
        return False
    return (run.kind == "brax" or step >= run.total_steps
            or os.path.isdir(os.path.join(runs, run.name)))


def diverged(results: str, run) -> dict | None:
    """The record of a program whose training diverged (its published diverged.json), or None;
    only for the code it diverged with (a program pinned since to other code trains again)."""
    record = _read_json(os.path.join(results_dir(results, run), DIVERGED_FILE))
    return record if record and record.get("pin") == run.code else None


def run_step(runs: str, run) -> int:
    """How far the run directory got: its summary's step, else its newest checkpoint."""
    run_dir = os.path.join(runs, run.name)
    if run.kind == "brax":
        done = [_read_json(os.path.join(run_dir, f"seed{s}", "summary.json")) for s in run.seeds]
        return min(int(d["step"]) if d else 0 for d in done)
    summary = _read_json(os.path.join(run_dir, "summary.json"))
    if summary:
        return int(summary["step"])
    ckpt = os.path.join(run_dir, "checkpoints")
    steps = [int(n) for n in os.listdir(ckpt) if n.isdigit()] if os.path.isdir(ckpt) else []
    return max(steps, default=0)


def _cost_kind(run) -> str:
    """Which DEFAULT_S_PER_STEP a run costs: brax, sac, or catsac for any run that trains a
    curiosity model (CAT-SAC, SAC with an intrinsic bonus or with a diagnostic model)."""
    if run.kind == "brax":
        return "brax"
    keys = dict(k.split("=", 1) for k in run.keys)
    trains_model = keys.get("bonus", "none") != "none" or keys.get("curiosity", "none") != "none"
    return "catsac" if keys["algo"] == "catsac" or trains_model else "sac"


def _seed_share(run) -> float:
    """The program's runs (seeds x sweep grid points) relative to a 2-seed program (its wall
    time grows with them)."""
    if run.kind == "brax":
        return 1.0
    keys = dict(k.split("=", 1) for k in run.keys)
    points = math.prod(len(v.split(",")) for k, v in keys.items() if k.startswith("sweep."))
    return int(keys["seeds"]) * points / RATE_RUNS


def _env(run) -> str:
    return run.env if run.kind == "brax" else dict(k.split("=", 1) for k in run.keys)["env"]


def _cpu_kind(segments: list[dict]) -> str | None:
    """The CPU kind (`machine.cpu_kind()`) all `segments` ran on; None for several or none."""
    kinds = {(s.get("machine") or {}).get("cpu_kind") for s in segments}
    return kinds.pop() if len(kinds) == 1 else None


# A run's segments on one CPU kind say how fast it goes there once they cover this many env
# steps (fewer are mostly compilation).
OWN_RATE_STEPS = 20_000


def _segment_rates(segments: list[dict]) -> dict[str | None, float]:
    """{CPU kind (None: not recorded): seconds per env step of the run's segments on it}, for
    the kinds whose segments cover OWN_RATE_STEPS env steps."""
    parts: dict[str | None, list[float]] = {}
    for segment in segments:
        part = parts.setdefault(_cpu_kind([segment]), [0.0, 0.0])
        part[0] += segment["wall_s"]
        part[1] += segment["to_step"] - segment["from_step"]
    return {cpu: wall / steps for cpu, (wall, steps) in parts.items() if steps >= OWN_RATE_STEPS}


# (env, cost kind, seconds per env step of a 2-run program, the CPU kind it ran on or None)
Rate = tuple[str, str, float, str | None]


def _rates(results: str, tasks: list[Task]) -> list[Rate]:
    """The rate of each finished run; one per CPU kind for a run that ran on several (from
    its segments on each)."""
    rates = []
    for task in tasks:
        other = task.run
        record = _read_json(os.path.join(results_dir(results, other), CAMPAIGN_FILE))
        step = result_step(results, other)
        if not (record and step and record.get("wall_s")) or diverged(results, other):
            continue  # (a diverged one's wall time has a segment its summary does not count)
        segments = record.get("segments", [])
        cpu = _cpu_kind(segments)
        if cpu is None and segments and all("to_step" in s for s in segments):
            per_cpu = _segment_rates(segments).items()
        else:  # one kind (or a Brax run: its seeds' segments ran side by side)
            per_cpu = [(cpu, record["wall_s"] / step)]
        rates += [(_env(other), _cost_kind(other), rate / _seed_share(other), kind)
                  for kind, rate in per_cpu]
    return rates


def _reference_rates(reference: Reference | None) -> list[Rate]:
    return [rate for pair in reference or () for rate in _rates(*pair)]


def _own_rates(runs: str | None, run) -> dict[str | None, float]:
    """{CPU kind: seconds per env step of a 2-run program} from the run directory's finished
    segments."""
    record = _read_json(os.path.join(runs, run.name, CAMPAIGN_FILE)) if runs else None
    return {cpu: rate / _seed_share(run)
            for cpu, rate in _segment_rates((record or {}).get("segments", [])).items()}


def _estimates(rates: list[Rate], env: str, kind: str) -> list[float | None]:
    """From `rates`, best first: the same env and cost kind; the same env's other kind times
    the two kinds' mean ratio on the envs that have both (an env's speed is mostly its physics
    and how long its episodes last); the same kind on any env."""
    def mean(env_, kind_):
        values = [r for e, k, r, _ in rates if k == kind_ and env_ in (None, e)]
        return sum(values) / len(values) if values else None

    other = {"sac": "catsac", "catsac": "sac"}.get(kind)
    ratios = [mean(e, kind) / mean(e, other) for e in sorted({e for e, _, _, _ in rates})
              if mean(e, kind) and mean(e, other)]
    same_env_other = mean(env, other)
    scaled = (same_env_other * sum(ratios) / len(ratios)
              if same_env_other is not None and ratios else None)
    return [mean(env, kind), scaled, mean(None, kind)]


def cpu_factors(rates: list[Rate], cpu: str) -> dict[str | None, float]:
    """{another CPU kind (None: not recorded): how much longer a program takes on `cpu` than
    there}: the geometric mean, over the envs and cost kinds measured on `cpu`, of the rate
    measured over the one the other kind's runs give for the same env (the same kind, else
    the other kind times the kinds' ratio); kinds with no such env are left out. Machines that
    call themselves the same differ by 3x here, and a wall time also counts whatever ran
    beside the program."""
    here = [r for r in rates if r[3] == cpu]
    factors = {}
    for other in sorted({r[3] for r in rates} - {cpu}, key=str):
        there = [r for r in rates if r[3] == other]
        logs = []
        for env, kind in sorted({(e, k) for e, k, _, _ in here}):
            predicted = next((r for r in _estimates(there, env, kind)[:2] if r), None)
            if predicted:
                logs.append(math.log(_estimates(here, env, kind)[0] / predicted))
        if logs:
            factors[other] = math.exp(sum(logs) / len(logs))
    return factors


def seconds_per_step(results: str, run, tasks: list[Task], runs: str | None = None,
                     reference: Reference | None = None, cpu: str | None = None) -> float:
    """Wall seconds per env step of `run` on CPU kind `cpu` (this machine's by default).

    Best first, each rung measured on this CPU kind before the other kinds' measurements
    (each kind's times its `cpu_factors` where it has one), and the finished runs among
    `tasks` in `results` before those of the `reference` campaigns (the Brax Table 1 runs,
    which the ablations and the Gymnasium campaign start from; both suites' Table 1 runs for
    their re-runs): finished runs of the same env and cost kind (and after them the run's own
    segments so far, in `runs`); the same env's other kind times the kinds' ratio; the same
    kind on any env; DEFAULT_S_PER_STEP. A measurement on the same env beats one on another
    env wherever it was made."""
    env, kind = _env(run), _cost_kind(run)
    cpu = machine.cpu_kind() if cpu is None else cpu
    ours, refs = _rates(results, tasks), _reference_rates(reference)
    factors = cpu_factors(ours + refs, cpu)
    here = [_estimates([r for r in rates if r[3] == cpu], env, kind) for rates in (ours, refs)]
    there = [_estimates([(e, k, r * factors.get(c, 1.0), c) for e, k, r, c in rates if c != cpu],
                        env, kind) for rates in (ours, refs)]
    own = _own_rates(runs, run)
    own_there = [rate * factors.get(c, 1.0) for c, rate in own.items() if c != cpu]
    chain = [here[0][0], own.get(cpu), here[1][0],
             there[0][0], sum(own_there) / len(own_there) if own_there else None, there[1][0]]
    for rung in (1, 2):
        chain += [here[0][rung], here[1][rung], there[0][rung], there[1][rung]]
    chain.append(DEFAULT_S_PER_STEP[kind])  # whose CPU is not recorded
    return next(rate for rate in chain if rate is not None) * _seed_share(run)


def seconds_left(task: Task, results: str, runs: str, tasks: list[Task],
                 reached: int | None = None, reference: Reference | None = None) -> float:
    """Estimated wall seconds to train `task` from where its run directory is (or `reached`)."""
    run = task.run
    reached = run_step(runs, run) if reached is None else reached
    start = reached if run.kind == "ours" and reached < task.until else 0
    return (task.until - start) * seconds_per_step(results, run, tasks, runs, reference)


# A program is started before a --finish-by time only if its estimate, stretched by this
# factor and a start-up allowance (imports, compilation, the first evaluation; not in a
# resumed run's per-step rate), ends before it: the estimates come from whole-run wall times
# on machines whose speed varies by some 10% from day to day.
FIT_FACTOR = 1.1
FIT_START_S = 180.0


def fits(left_s: float, now: float, finish_by: float) -> bool:
    return now + left_s * FIT_FACTOR + FIT_START_S <= finish_by


def _recorded(results: str, run, since: int, until: int) -> tuple[float, list[str]]:
    """(wall seconds, CPU kinds) that the run's published segments from env step `since` to
    `until` took: what its committed results record of one stage."""
    record = _read_json(os.path.join(results_dir(results, run), CAMPAIGN_FILE)) or {}
    segments = [s for s in record.get("segments", [])
                if s.get("from_step", since) >= since and s.get("to_step", until) <= until]
    kinds = sorted({(s.get("machine") or {}).get("cpu_kind") or "" for s in segments})
    return sum(s.get("wall_s", 0.0) for s in segments), kinds


def plan(tasks: list[Task], results: str, runs: str, finish_by: float | None = None,
         now: float | None = None, reference: Reference | None = None) -> str:
    """What is done and what is left; with `finish_by` (a time.time()), also which tasks a
    campaign started `now` would run before it (those marked "fits"). A done task also says
    what its results record (the wall time and CPU kind of its segments), and the last lines
    what running everything again from scratch would take here."""
    lines, left_s, scratch_s, recorded_s = [], 0.0, 0.0, 0.0
    width = max((len(task.run.name) for task in tasks), default=0)
    planned: dict[str, int] = {}  # where an earlier task of the same run will have left it
    staged: dict[str, int] = {}  # the step the run's previous task ends at (from scratch)
    clock = time.time() if now is None else now  # when a --finish-by campaign would be
    fitting, deferred = [], set()
    for task in tasks:
        run = task.run
        stage_from = staged.get(run.name, 0) if run.kind == "ours" else 0
        staged[run.name] = task.until
        stage_s = seconds_left(task, results, runs, tasks, stage_from, reference)
        scratch_s += stage_s
        done, reached = result_step(results, run), run_step(runs, run)
        record = diverged(results, run)
        if record:
            lines.append(f"diverged {run.name:{width}s} to {task.until:>7d}  (non-finite from "
                         f"step {record.get('first_nonfinite_step')}; results to step "
                         f"{record.get('results_to_step')})")
            continue
        if stage_done(results, runs, task):
            wall, kinds = _recorded(results, run, stage_from, task.until)
            recorded_s += wall
            named = ", ".join(k for k in kinds if k)
            on = (f" on {named}" + (" and a CPU kind not recorded" if "" in kinds else "")
                  if named else " (CPU kind not recorded)")
            took = f"; recorded {datetime.timedelta(seconds=int(wall))}{on}" if wall else ""
            lines.append(f"done   {run.name:{width}s} to {task.until:>7d}  (results at step {done}"
                         f"{took}; from scratch here about {datetime.timedelta(seconds=int(stage_s))})")
            continue
        reached = max(reached, planned.get(run.name, 0))
        planned[run.name] = task.until
        start = reached if run.kind == "ours" and reached < task.until else 0
        left = seconds_left(task, results, runs, tasks, reached, reference)
        left_s += left
        where = f"resumes at {start}" if start else "starts"
        mark = ""
        if finish_by is not None:
            if run.name not in deferred and fits(left, clock, finish_by):
                clock += left
                fitting.append(left)
                mark = "  fits"
            else:
                deferred.add(run.name)  # its later stages wait for it
        lines.append(f"left   {run.name:{width}s} to {task.until:>7d}  {where}, about "
                     f"{datetime.timedelta(seconds=int(left))}{mark}")
    lines.append(f"left in all: about {datetime.timedelta(seconds=int(left_s))} "
                 f"(results: {results}, run directories: {runs})")
    cpu = machine.cpu_kind()
    lines.append(f"from scratch, all {len(tasks)} task(s) here ({cpu}): about "
                 f"{datetime.timedelta(seconds=int(scratch_s))}"
                 + (f"; the done ones' results record {datetime.timedelta(seconds=int(recorded_s))}"
                    if recorded_s else ""))
    factors = cpu_factors(_rates(results, tasks) + _reference_rates(reference), cpu)
    if factors:
        lines.append(f"this machine ({cpu}): other CPU kinds' runs count times " + ", ".join(
            f"{factor:.2f} ({other or 'not recorded'})" for other, factor in factors.items())
            + ", as the runs finished here compare with theirs")
    if finish_by is not None:
        lines.append(f"before {_clock(finish_by)}: {len(fitting)} task(s) fit (\"fits\"), about "
                     f"{datetime.timedelta(seconds=int(sum(fitting)))}; then the campaign stops")
    return "\n".join(lines)


def selected(tasks: list[Task], only: str | None) -> list[Task]:
    """The tasks whose run name contains one of `only`'s comma-separated parts (all of them
    without `only`); ValueError (one line) where a part matches none."""
    if not only:
        return tasks
    parts = [p for p in only.split(",") if p]
    missing = [p for p in parts if not any(p in task.run.name for task in tasks)]
    if missing or not parts:
        names = sorted({task.run.name for task in tasks})
        raise ValueError(f"--only {missing[0] if missing else only} matches no program; "
                         f"the programs: {', '.join(names[:6])}{', ...' if len(names) > 6 else ''}")
    return [task for task in tasks if any(p in task.run.name for p in parts)]


def by_hand(tasks: list[Task], results: str) -> str:
    """Each selected program's own command line (at its last stage's total_steps), as one runs
    it without the campaign: at its pinned commit in a git worktree where it has one, else
    from this checkout (whose commit its published results record, if any)."""
    last: dict[str, Task] = {}
    for task in tasks:
        last[task.run.name] = task
    blocks = ["# from the repository root, with its environment active (. .venv/bin/activate: a "
              "worktree has none of its own); run_dir=runs/<program> is relative to where it runs"]
    for task in last.values():
        run = task.run
        if run.kind != "ours":
            blocks.append(f"# {run.name}: Brax's own SAC, one process per seed\n" + "\n".join(
                f"python experiments/campaigns/campaign.py --brax-worker {run.env} {seed} {task.until} "
                f"runs/{run.name}/seed{seed}" for seed in run.seeds))
            continue
        train = " ".join(["python -m catsac_jax.train", *run.keys, f"total_steps={task.until}",
                          f"run_dir=runs/{run.name}"])
        record = _read_json(os.path.join(results_dir(results, run), CAMPAIGN_FILE)) or {}
        commits = sorted({s.get("commit") for s in record.get("segments", []) if s.get("commit")})
        if run.code:
            full = _git("rev-parse", "--verify", "--quiet", f"{run.code}^{{commit}}") or run.code
            tree = f"../catsac_jax-{full[:10]}"
            blocks.append(f"# {run.name}: catsac_jax/ of the pinned commit {full}\n"
                          f"git worktree add {tree} {full} && cd {tree}\n{train}")
        else:
            said = (f" (its results were produced at {', '.join(c[:10] for c in commits)}: "
                    f"git worktree add ../catsac_jax-{commits[-1][:10]} {commits[-1]} for the same code)"
                    if commits else "")
            blocks.append(f"# {run.name}: from this checkout{said}\n{train}")
    return "\n\n".join(blocks)


def _clock(when: float) -> str:
    """A time.time() as the local date and time to the minute."""
    return datetime.datetime.fromtimestamp(when).isoformat(" ", timespec="minutes")


def finish_by_time(text: str, now: float | None = None) -> float:
    """--finish-by's value as a time.time(): HH:MM (its next occurrence, local time: 01:20
    typed at 23:00 is tomorrow's, as `at` reads it) or an ISO 8601 date and time (local unless
    it names a zone). ValueError says what is wrong in one line."""
    now = time.time() if now is None else now
    today = datetime.datetime.fromtimestamp(now)
    try:
        if len(text) <= 5 and ":" in text:
            hour, minute = (int(part) for part in text.split(":"))
            when = today.replace(hour=hour, minute=minute, second=0, microsecond=0)
            if when.timestamp() <= now:
                when += datetime.timedelta(days=1)
        else:
            when = datetime.datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a time: give HH:MM or an ISO date and time, "
                         "e.g. 2026-12-18T12:50") from None
    stamp = when.timestamp()
    if stamp <= now:
        raise ValueError(f"{text!r} is already past ({_clock(now)} now)")
    return stamp


# ---------------------------------------------------------------- provenance

def _git(*args: str, cwd: str = REPO) -> str:
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def code_tree(commit: str, runs: str) -> tuple[str, str]:
    """(full commit, a directory holding catsac_jax/ as of `commit`): extracted from this
    repository once, under the run directories, so that a pinned run trains with that code
    whatever the checkout holds (`python -m catsac_jax.train` imports from its working
    directory first). ValueError if the commit is not in the repository."""
    full = _git("rev-parse", "--verify", "--quiet", f"{commit}^{{commit}}")
    if not full:
        raise ValueError(f"commit {commit} is not in this repository (git fetch it)")
    tree = os.path.join(runs, ".code", full)
    if not os.path.isdir(tree):
        staging = tree + ".incomplete"
        shutil.rmtree(staging, ignore_errors=True)
        os.makedirs(staging)
        archive = subprocess.run(["git", "archive", full, "catsac_jax"], cwd=REPO,
                                 capture_output=True, check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(staging, filter="data")
        os.rename(staging, tree)
    return full, tree


def provenance(pinned: str | None = None) -> dict:
    """The code a segment runs (the `pinned` commit's extracted tree, else this checkout, with
    its uncommitted changes to what a run depends on) and the machine it runs on."""
    if pinned:
        return {"commit": pinned, "uncommitted_changes": [], "machine": _machine()}
    dirty = [line[3:] for line in _git("status", "--porcelain").splitlines()
             if line[3:].startswith(("catsac_jax/", "experiments/campaigns/", "pyproject",
                                     "requirements"))]
    return {"commit": _git("rev-parse", "HEAD"), "uncommitted_changes": dirty,
            "machine": _machine()}


def _machine() -> dict:
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem_gib = float("nan")
    versions = {}
    for package in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return {"host": platform.node(), "cpu": machine.cpu_model(), "cpu_kind": machine.cpu_kind(),
            "cores": os.cpu_count(),
            "memory_gib": round(mem_gib, 1), "python": platform.python_version(), **versions}


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def rundir_metrics(run_dir: str) -> list[dict]:
    """A run directory's metrics.csv rows ([] if none)."""
    try:
        with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
            return list(csv.DictReader(fh))
    except OSError:
        return []


def _add_segment(path: str, segment: dict) -> dict:
    """Append one segment to a campaign.json and refresh its totals; returns the record."""
    record = _read_json(path) or {"segments": []}
    record["segments"].append(segment)
    record["commits"] = list(dict.fromkeys(s["commit"] for s in record["segments"] if s["commit"]))
    record["wall_s"] = sum(s["wall_s"] for s in record["segments"])
    with open(path + ".tmp", "w") as fh:
        json.dump(record, fh, indent=2)
    os.replace(path + ".tmp", path)
    return record


def _publish(files: dict[str, str], out: str) -> None:
    """Put `files` ({name: source path}) into `out` at once: a reader sees the old set or the
    new one, never a mix; a copy that fails (a full disk) leaves the old set and no staging
    folder beside it, and raises."""
    staging, old = out + ".incomplete", out + ".old"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        os.makedirs(staging)
        for name, source in files.items():
            shutil.copy2(source, os.path.join(staging, name))
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(out):
        os.rename(out, old)
    os.rename(staging, out)
    shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------- running

def exit_text(code: int) -> str:
    """A child's exit code in words: a negative one is the signal that killed it."""
    if code >= 0:
        return f"exit {code}"
    try:
        name = signal.Signals(-code).name
    except ValueError:
        name = f"signal {-code}"
    why = (": by the kernel's out-of-memory killer if no one sent it (`dmesg` says); the "
           "run resumes from its last checkpoint" if -code == signal.SIGKILL else "")
    return f"killed by {name}{why}"


# What a trainer prints once it has heard a stop signal (catsac_jax.host.stops), and how long after
# the signal its next progress line may still have been on its way.
STOP_HEARD = ("SIGINT: stopping", "SIGTERM: stopping", "SIGHUP: stopping", "stopped:")
LOST_STOP_AFTER_S = 2.0


class Campaign:
    """Runs tasks one after the other; a SIGINT / SIGTERM / SIGHUP goes to the running trainers
    once (they are in their own session, so a terminal's Ctrl-C or hang-up does not reach them
    twice, and reaches them only through the campaign, which then records their segment)."""

    def __init__(self, tasks: list[Task], results: str, runs: str, log=None, commit=False,
                 name: str = "mujoco", report: str = "make mujoco-report", lock: str | None = None,
                 reports: list[tuple[list[str], str]] | None = None, finish_by: float | None = None,
                 reference: Reference | None = None,
                 analyses: list[tuple[list[str], str]] | None = None):
        # Absolute: a pinned run's trainer works in its code's directory.
        self.tasks, self.results, self.commit = tasks, results, commit
        # The commands that rewrite the reports from the results after each finished program
        # (their "wrote <path>" lines name the files), each with what a user types to run it by
        # hand, so that the committed tables and figures are never behind the committed runs.
        self.reports = reports or []
        # (command, name) of each analysis run on the checkpoint that ends each stage of a run
        # (`command RUN_DIR --step S --out FILE`): its <name>-<S>.csv is published with the
        # results, since the run directories (and their checkpoints) are not kept.
        self.analyses = analyses or []
        self.runs = os.path.abspath(runs)
        self.lock = lock or os.path.join(os.path.dirname(os.path.abspath(runs)), LOCK_FILE)
        self.name, self.report = name, report  # in the log's last line and commit messages
        self.log = log
        self.children: list[subprocess.Popen] = []
        self.stop_signal = 0
        self.stop_asked_at = 0.0  # time.monotonic() of the first signal
        # A time.time() by which the campaign stops (--finish-by): it starts only tasks whose
        # estimate fits before it (`fits`), the first in order, and at that time it stops the
        # running one as a SIGINT would, so that nothing is left half-done when a session (or
        # the machine's loan) ends.
        self.finish_by = finish_by
        self.reference = reference  # whose finished runs the estimates fall back on
        self.reached_finish_by = False
        self.reporting = False  # while the report command runs
        self.divergence: str | None = None  # the running trainer's non-finite-values line

    def _say(self, text: str) -> None:
        line = f"[{_now()}] {text}"
        try:
            print(line, flush=True)
        except OSError:  # the terminal or the pipe read it is gone: the log still has it,
            with contextlib.suppress(OSError, ValueError):  # and exit flushes nothing there
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        if self.log:
            try:
                self.log.write(line + "\n")
                self.log.flush()
            except OSError as err:  # a full disk: the campaign goes on, its lines here only
                log, self.log = self.log, None
                with contextlib.suppress(OSError):
                    log.close()
                self._say(f"the campaign log {log.name} cannot be written ({err}): its lines "
                          "go on here only")

    def _on_signal(self, signum, _frame) -> None:
        if signum == signal.SIGHUP:  # the terminal is gone: writes to it would fail (EIO)
            detach_from_closed_terminal()
            if self.stop_signal:  # one hang-up arrives more than once: it never kills
                return
        first = not self.stop_signal
        self.stop_signal = self.stop_signal or signum
        if first:
            self.stop_asked_at = time.monotonic()
        for child in self.children:
            if child.poll() is None:  # a second signal also reaches the trainers: they die
                child.send_signal(self._forwarded() if first else signal.SIGKILL)

    def _forwarded(self) -> int:
        """The signal the children get for the campaign's stop signal: a hang-up as SIGTERM,
        which every pinned trainer's code stops on with a checkpoint (older ones die of SIGHUP)."""
        return signal.SIGTERM if self.stop_signal == signal.SIGHUP else self.stop_signal

    def run(self) -> int:
        os.makedirs(os.path.dirname(self.lock), exist_ok=True)
        lock = open(self.lock, "a+")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            self._say(f"another campaign is running (it holds {lock.name}): one heavy run at a "
                      "time; start this one when it has finished")
            return 1
        with lock:
            return self._run_tasks()

    def _on_finish_by(self, _signum, frame) -> None:
        if self.stop_signal:  # a stop was already asked for: a second signal would kill
            return
        self.reached_finish_by = True
        if self.reporting:  # the running report finishes, the rest wait, and the campaign stops
            self.stop_signal, self.stop_asked_at = signal.SIGINT, time.monotonic()
        else:
            self._on_signal(signal.SIGINT, frame)

    def _fits(self, task: Task, deferred: dict[str, float]) -> bool:
        """Whether `task` may start now under --finish-by; one that may not goes to
        `deferred` ({run name: estimate}), and so do its run's later stages."""
        if self.finish_by is None:
            return True
        if task.run.name in deferred:
            return False
        left = seconds_left(task, self.results, self.runs, self.tasks, reference=self.reference)
        if fits(left, time.time(), self.finish_by):
            return True
        deferred[task.run.name] = left
        return False

    def _run_tasks(self) -> int:
        stops = [signal.SIGINT, signal.SIGTERM]
        if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:  # ignored: `nohup`'s request
            stops.append(signal.SIGHUP)
        handlers = {s: signal.signal(s, self._on_signal) for s in stops}
        if self.finish_by is not None:
            handlers[signal.SIGALRM] = signal.signal(signal.SIGALRM, self._on_finish_by)
            signal.setitimer(signal.ITIMER_REAL, max(self.finish_by - time.time(), 0.001))
            self._say(f"runs until {_clock(self.finish_by)} (--finish-by): starts only what "
                      "fits before it, and stops what runs at that time with a checkpoint")
        deferred: dict[str, float] = {}
        try:
            for task in self.tasks:
                if self.stop_signal:
                    break
                if stage_done(self.results, self.runs, task) or not self._fits(task, deferred):
                    continue
                code = (self._ours if task.run.kind == "ours" else self._brax)(task)
                if self.stop_signal:
                    break
                if code != 0:
                    self._say(f"{task.run.name} failed ({exit_text(code)}): the campaign stops here; "
                              "see the log above, fix it, and start the campaign again")
                    return 1
        except OSError as err:  # a write of the campaign's own (a record, the results) failed
            codes = self._stop_children()
            stopped = (f"; the running program was stopped as Ctrl-C stops it "
                       f"({', '.join(exit_text(c) for c in codes)})" if codes else "")
            self._say(f"the campaign stops: {err}{stopped}; fix it (a full disk?) and start "
                      "the campaign again")
            return 1
        finally:
            if self.finish_by is not None:
                signal.setitimer(signal.ITIMER_REAL, 0)
            for s, handler in handlers.items():
                signal.signal(s, handler)
        if self.reached_finish_by:
            self._say(f"reached {_clock(self.finish_by)} (--finish-by): stopped with a "
                      "checkpoint; start the campaign again to continue")
            return 0
        if self.stop_signal:
            self._say(f"stopped by {signal.Signals(self.stop_signal).name}: start the campaign "
                      "again to continue")
            return 128 + self.stop_signal
        if deferred:
            name, left = next(iter(deferred.items()))
            self._say(f"nothing else fits before {_clock(self.finish_by)} (--finish-by): "
                      f"{len(deferred)} program(s) left, the first {name} (about "
                      f"{datetime.timedelta(seconds=int(left))}); start the campaign again to "
                      "continue")
            return 0
        self._say(f"the campaign is complete: {self.report} draws the figures and tables")
        return 0

    def _stop_children(self) -> list[int]:
        """The running children stopped as a SIGINT stops them (a trainer: with a checkpoint,
        and a lost signal sent again, as `_relay` does), their output read to the end and
        discarded; their exit codes."""
        if not self.stop_signal:
            self._on_signal(signal.SIGINT, None)
        codes = []
        for child in list(self.children):
            with contextlib.suppress(OSError, ValueError):
                codes.append(self._relay(child, []))
        return codes

    def _child(self, cmd: list[str], output=subprocess.PIPE, cwd: str = REPO) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=output, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True)
        self.children.append(proc)
        return proc

    def _relay(self, proc: subprocess.Popen, lines: list[str] | None = None) -> int:
        """The child's output into the log (or into `lines`), line by line, until it exits;
        its exit code. A stop signal that a trainer did not hear is sent again, once
        (`_stop_was_lost`)."""
        stop_heard = resent = False
        for line in proc.stdout or ():
            line = line.rstrip("\n")
            if self.stop_signal and not (stop_heard or resent):
                stop_heard = line.startswith(STOP_HEARD)
                if not stop_heard and self._stop_was_lost(line):
                    resent = True
                    self._say(f"the trainer goes on as if it had not heard the "
                              f"{signal.Signals(self._forwarded()).name}: sent again")
                    proc.send_signal(self._forwarded())
            if DIVERGED_SAID in line:
                self.divergence = line
            if lines is not None:
                lines.append(line)
            elif line and "settotalmass" not in line:  # MuJoCo's deprecation note on every start
                self._say(line)
        code = proc.wait()
        self.children.remove(proc)
        return code

    def _stop_was_lost(self, line: str) -> bool:
        """Whether a trainer's output line shows that the stop signal did not reach it: a
        progress line well after the signal, with no word of stopping before it. A signal in
        a trainer's start-up, before its own handler is set, can be lost: Python drops the
        KeyboardInterrupt when it is raised inside a garbage-collector callback (JAX has one).
        A trainer that did hear it says so at once, and a second signal would kill it."""
        return (line.startswith("step ")
                and time.monotonic() - self.stop_asked_at > LOST_STOP_AFTER_S)

    def _ours(self, task: Task) -> int:
        run, run_dir = task.run, os.path.join(self.runs, task.run.name)
        if run_step(self.runs, run) < task.until:
            cwd, commit = REPO, None
            if run.code:
                try:
                    commit, cwd = code_tree(run.code, self.runs)
                except (ValueError, OSError, subprocess.CalledProcessError, tarfile.TarError) as err:
                    self._say(f"{run.name}: its code could not be set up: {err}")
                    return 1
                record = _read_json(os.path.join(run_dir, CAMPAIGN_FILE)) or {}
                other = sorted({s.get("commit") for s in record.get("segments", [])
                                if s.get("commit")} - {commit})
                if os.path.isdir(run_dir) and other:  # a pin changed under a started run
                    self._say(f"{run.name}: {run_dir} trained with commit {', '.join(other)}, "
                              f"and the program is now pinned to {commit}: one run, one code; "
                              "move the directory away to start it again")
                    return 1
                self._say(f"{run.name}: trains with catsac_jax/ of commit {commit} ({cwd})")
            base = [sys.executable, "-m", "catsac_jax.train"]
            if os.path.isdir(run_dir):
                cmd = base + [f"resume={run_dir}", f"total_steps={task.until}"]
            else:
                os.makedirs(self.runs, exist_ok=True)
                cmd = base + list(run.keys) + [f"total_steps={task.until}", f"run_dir={run_dir}"]
            from_step = run_step(self.runs, run)
            self._say(f"{run.name}: {' '.join(cmd[1:])}")
            started, start, code_and_machine = _now(), time.time(), provenance(commit)
            self.divergence = None
            code = self._relay(self._child(cmd, cwd=cwd))
            if not os.path.isdir(run_dir):  # stopped before the run directory was born
                return code
            _add_segment(os.path.join(run_dir, CAMPAIGN_FILE), {
                "command": " ".join(["python"] + cmd[1:]), **code_and_machine, "started": started,
                "ended": _now(), "wall_s": round(time.time() - start, 1), "exit_code": code,
                "from_step": from_step, "to_step": run_step(self.runs, run)})
            if code == 1 and self.divergence and not self.stop_signal:
                return self._publish_diverged(run, run_dir, self.divergence)
            if code != 0:
                return code
        code = self._analyse(run, run_dir, task.until)
        if code != 0:
            return code
        files = {name: os.path.join(run_dir, name) for name in RESULT_FILES + (CAMPAIGN_FILE,)}
        analysed = os.path.join(run_dir, ANALYSES_DIR)
        if os.path.isdir(analysed):
            files.update({n: os.path.join(analysed, n) for n in sorted(os.listdir(analysed))
                          if n.endswith(".csv")})
        if run_step(self.runs, run) >= run.total_steps:
            exported = self._export_policies(run, run_dir)
            if exported is None:
                return 1
            files.update(exported)
        _publish(files, results_dir(self.results, run))
        self._say(f"{run.name}: results at step {result_step(self.results, run)} in "
                  f"{results_dir(self.results, run)}")
        self._commit(run, task.until)
        # A campaign with analyses publishes a table at every stage: its report follows each,
        # so that the committed report is never behind the committed tables.
        if self.analyses or result_step(self.results, run) >= run.total_steps:
            self._refresh_report(run)
        return 0

    def _publish_diverged(self, run, run_dir: str, said: str) -> int:
        """A program whose trainer stopped on non-finite values: a result, not a fault of the
        campaign. Its results so far are published with diverged.json (the trainer's line,
        the first non-finite step, the last step published), its later stages are skipped
        (`stage_done`) and the campaign goes on."""
        message = said.split("error: ", 1)[-1]
        first = message.split("from env step ", 1)[-1].split(":", 1)[0]
        rows = rundir_metrics(run_dir)
        # The trainer's own record where its code writes one (the runs, quantities, checkpoint).
        trainer = _read_json(os.path.join(run_dir, DIVERGED_FILE)) or {}
        record = {**trainer, "message": message,
                  "first_nonfinite_step": int(first) if first.isdigit()
                  else trainer.get("first_nonfinite_step"),
                  "results_to_step": max((int(r["step"]) for r in rows), default=0),
                  "pin": run.code}
        with open(os.path.join(run_dir, DIVERGED_FILE + ".tmp"), "w") as fh:
            json.dump(record, fh, indent=2)
        os.replace(os.path.join(run_dir, DIVERGED_FILE + ".tmp"), os.path.join(run_dir, DIVERGED_FILE))
        files = {name: os.path.join(run_dir, name)
                 for name in RESULT_FILES + (CAMPAIGN_FILE, DIVERGED_FILE)
                 if os.path.exists(os.path.join(run_dir, name))}
        analysed = os.path.join(run_dir, ANALYSES_DIR)
        if os.path.isdir(analysed):
            files.update({n: os.path.join(analysed, n) for n in sorted(os.listdir(analysed))
                          if n.endswith(".csv")})
        out = results_dir(self.results, run)
        _publish(files, out)
        self._say(f"{run.name} diverged (non-finite from step {record['first_nonfinite_step']}): "
                  f"its results to step {record['results_to_step']} are in {out} with "
                  f"{DIVERGED_FILE}, its later stages are skipped, and the campaign goes on (to "
                  "train it again, remove that folder and its run directory)")
        self._commit(run, record["results_to_step"])
        self._refresh_report(run)
        return 0

    def _analyse(self, run, run_dir: str, step: int) -> int:
        """Each analysis of the checkpoint at `step` that is not done yet (0, or the exit code
        of the one that failed: said). An analysis writes its file whole or not at all."""
        for command, name in self.analyses:
            out = os.path.join(run_dir, ANALYSES_DIR, f"{name}-{step}.csv")
            if os.path.exists(out):
                continue
            if self.stop_signal:  # not published without it: the next start analyses it
                return 128 + self.stop_signal
            self._say(f"{run.name}: {name} at step {step}")
            code = self._relay(self._child(command + [run_dir, "--step", str(step), "--out", out]))
            if code != 0:
                if not self.stop_signal:
                    self._say(f"{run.name}: {name} at step {step} failed (exit {code})")
                return code
        return 0

    def _export_policies(self, run, run_dir: str) -> dict[str, str] | None:
        """{file name: path} of the finished run's final policies, one file per seed and grid
        point (`python -m catsac_jax.policy`), published with its results: the checkpoints
        stay behind, and what is evaluated later (sim-to-sim) needs the actors. None if the
        export failed (said). Always exported afresh from the final checkpoint, into a folder
        only the campaign writes, and checked: one file per run, each of the final step."""
        out = os.path.join(run_dir, POLICIES_DIR)
        staging = out + ".incomplete"
        shutil.rmtree(staging, ignore_errors=True)
        code = self._relay(self._child([sys.executable, "-m", "catsac_jax.policy", run_dir,
                                        f"step={run.total_steps}", f"out={staging}"]))
        from catsac_jax import rundir  # the config alone: no JAX
        from catsac_jax.config import runs

        names = sorted(os.listdir(staging)) if os.path.isdir(staging) else []
        expected = runs(rundir.load_config(os.path.join(run_dir, rundir.CONFIG_FILE)))
        if code != 0 or len(names) != expected:
            self._say(f"{run.name}: its policies could not be exported (exit {code}, "
                      f"{len(names)} of {expected} files)")
            return None
        try:
            shutil.rmtree(out, ignore_errors=True)
            os.rename(staging, out)
        except OSError as err:
            self._say(f"{run.name}: its policies could not be put in place ({err})")
            return None
        return {name: os.path.join(out, name) for name in names}

    def _brax(self, task: Task) -> int:
        run, run_dir = task.run, os.path.join(self.runs, task.run.name)
        todo = [s for s in run.seeds
                if not _read_json(os.path.join(run_dir, f"seed{s}", "summary.json"))]
        procs, started, start, code_and_machine = {}, _now(), time.time(), provenance()
        for seed in todo:  # all at once: one CPU device each; they cannot resume
            out = os.path.join(run_dir, f"seed{seed}")
            shutil.rmtree(out, ignore_errors=True)
            os.makedirs(out)
            cmd = [sys.executable, os.path.abspath(__file__), "--brax-worker", run.env,
                   str(seed), str(task.until), out]
            self._say(f"{run.name} seed {seed}: {' '.join(cmd[1:])} (output in {out}/worker.log)")
            with open(os.path.join(out, "worker.log"), "w") as output:
                procs[seed] = (cmd, self._child(cmd, output))
        codes = {}
        for seed, (_, proc) in procs.items():
            codes[seed] = self._relay(proc)
            self._say(f"{run.name} seed {seed}: exit {codes[seed]}")
        for seed, (cmd, _) in procs.items():
            out = os.path.join(run_dir, f"seed{seed}")
            _add_segment(os.path.join(out, CAMPAIGN_FILE), {
                "command": " ".join(["python"] + cmd[1:]), **code_and_machine, "started": started,
                "ended": _now(), "wall_s": round(time.time() - start, 1),
                "exit_code": codes[seed], "seeds_at_once": len(procs)})
        if any(codes.values()):
            return next(c for c in codes.values() if c)
        rows, segments = [], []
        for seed in run.seeds:
            out = os.path.join(run_dir, f"seed{seed}")
            with open(os.path.join(out, "metrics.csv"), newline="") as fh:
                rows += list(csv.DictReader(fh))
            segments += _read_json(os.path.join(out, CAMPAIGN_FILE))["segments"]
        merged = os.path.join(run_dir, "merged")
        os.makedirs(merged, exist_ok=True)
        rows.sort(key=lambda r: (int(r["step"]), int(r["seed"])))
        with open(os.path.join(merged, "metrics.csv"), "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        final = [float(r["eval_return"]) for r in rows if int(r["step"]) == task.until]
        with open(os.path.join(merged, "summary.json"), "w") as fh:
            json.dump({"step": task.until, "seeds": len(run.seeds),
                       "final_eval_return_mean": sum(final) / len(final),
                       "final_eval_return_std": _std(final)}, fh, indent=2)
        record = {"segments": segments, "commits": list(dict.fromkeys(s["commit"] for s in segments)),
                  # the seeds ran side by side: the campaign's wall time is the longest segment's
                  "wall_s": max(s["wall_s"] for s in segments)}
        with open(os.path.join(merged, CAMPAIGN_FILE), "w") as fh:
            json.dump(record, fh, indent=2)
        _publish({name: os.path.join(merged, name)
                  for name in ("metrics.csv", "summary.json", CAMPAIGN_FILE)},
                 results_dir(self.results, run))
        self._say(f"{run.name}: results in {results_dir(self.results, run)}")
        self._commit(run, task.until)
        self._refresh_report(run)
        return 0

    def _refresh_report(self, run) -> None:
        """The reports rewritten, one after the other (and what they wrote committed with
        --commit); a failure is said and the campaign goes on: a report can be made by hand at
        any time."""
        written: list[str] = []
        for argv, by_hand in self.reports:
            if self.stop_signal:  # asked to stop (or --finish-by) during an earlier report
                self._say(f"not rewritten after {run.name} (stopping): run `{by_hand}` by hand")
                continue
            lines: list[str] = []
            self.reporting = True
            try:
                code = self._relay(self._child(argv), lines)
            finally:
                self.reporting = False
            if code != 0:
                self._say(f"the report failed (exit {code}): {lines[-1] if lines else ''}; run "
                          f"`{by_hand}` by hand")
                continue
            mine = [line[len("wrote "):] for line in lines if line.startswith("wrote ")]
            self._say(f"report rewritten after {run.name}: {len(mine)} files (`{by_hand}`)")
            written += mine
        if not self.commit or not written:
            return
        if not self._git_commit(written, f"{self.name} report after {run.name}"):
            self._say("the report is unchanged or could not be committed: check `git status`")

    def _git_commit(self, paths: list[str], message: str) -> bool:
        """`paths` committed in the results' repository; whether the commit was made."""
        _git("add", "--", *paths, cwd=self.results)
        _git("commit", "-q", "-m", message, "--", *paths, cwd=self.results)
        return _git("log", "-1", "--format=%s", cwd=self.results) == message

    def _commit(self, run, step: int) -> None:
        """In the repository that holds the results (which may not be the one whose code runs:
        a campaign can run from a separate worktree while the main one is edited)."""
        if not self.commit:
            return
        path = results_dir(self.results, run)
        done = self._git_commit([path], f"{self.name} results: {run.name} at step {step}")
        self._say(f"committed {path}" if done else f"could not commit {path}: commit it by hand")


def _std(values: list[float]) -> float:
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))


# ---------------------------------------------------------------- Brax's SAC, one seed

def brax_worker(env_name: str, seed: int, steps: int, out: str) -> int:
    """Brax's SAC with the paper's settings as far as its arguments allow; every evaluation
    (10 deterministic episodes) is a metrics.csv row as soon as it is made."""
    sys.path.insert(0, REPO)  # this checkout's catsac_jax, whatever the venv's install points to
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_force_host_platform_device_count=1")
    import functools

    import jax
    import jax._src.api as jax_api

    if not hasattr(jax, "device_put_replicated"):  # removed from jax; brax 0.14 still calls it
        jax.device_put_replicated = jax_api.device_put_replicated
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from catsac_jax import envs

    learning_starts, every = 5000, 1000
    columns = ["step", "seed", "eval_return", "eval_return_std", "env_steps_per_s", "walltime_s"]
    start = time.time()
    with open(os.path.join(out, "metrics.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()

        def progress(step, metrics):
            writer.writerow({"step": int(step), "seed": seed,
                             "eval_return": float(metrics["eval/episode_reward"]),
                             "eval_return_std": float(metrics["eval/episode_reward_std"]),
                             "env_steps_per_s": float(metrics.get("training/sps", math.nan)),
                             "walltime_s": round(time.time() - start, 2)})
            fh.flush()
            print(f"step {step}/{steps}  eval_return {float(metrics['eval/episode_reward']):.2f}",
                  flush=True)

        # Evaluations at 0, after the 5000 random steps + 1000, then every 1000 steps.
        sac.train(
            environment=envs.make(env_name, "mjx"), num_timesteps=steps, episode_length=1000,
            num_envs=1, num_eval_envs=10, learning_rate=3e-4, discounting=0.99, batch_size=256,
            num_evals=(steps - learning_starts) // every + 1, min_replay_size=learning_starts,
            max_replay_size=1_000_000, grad_updates_per_step=1, deterministic_eval=True,
            seed=seed, max_devices_per_host=1,
            network_factory=functools.partial(sac_networks.make_sac_networks,
                                              hidden_layer_sizes=(256, 256)),
            progress_fn=progress)
    with open(os.path.join(out, "metrics.csv"), newline="") as fh:
        final = [r for r in csv.DictReader(fh) if int(r["step"]) == steps]
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump({"step": steps, "seed": seed, "final_eval_return": float(final[0]["eval_return"]),
                   "wall_s": time.time() - start}, fh, indent=2)
    return 0


def command_line(argv, doc: str, tasks: list[Task], results: str, runs: str, runs_variable: str,
                 name: str, report: str, report_script: str,
                 reference: Reference | None = None,
                 more_reports: tuple[tuple[str, str, str], ...] = (),
                 analyses: tuple[tuple[str, str], ...] = ()) -> int:
    """A campaign's command line (--plan, --commit, --runs, --results, --finish-by): `tasks`
    trained into `runs`, their results copied to `results`, `report_script` (which `report`
    runs by hand) and then each of `more_reports` ((script, its make command, its option that
    takes the results directory)) run after each finished program; the estimates fall back on
    the `reference` campaigns' finished runs; each of `analyses` ((script, name)) runs on
    the checkpoint that ends each stage of a run (`Campaign.analyses`)."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--plan", action="store_true", help="print what is done and what is left")
    parser.add_argument("--commit", action="store_true",
                        help="git commit each run's results as soon as they are copied")
    parser.add_argument("--runs", default=runs, help="where the run directories live "
                        f"(default {runs_variable} or {runs})")
    parser.add_argument("--results", default=results, help=f"where results are copied (default {results})")
    parser.add_argument("--finish-by", metavar="TIME", type=_finish_by_arg,
                        help="HH:MM (its next occurrence) or an ISO date and time: start only "
                        "programs whose estimate fits before it, the first in order, and stop the running "
                        "one at that time with a checkpoint (with --plan: which fit)")
    parser.add_argument("--only", metavar="NAME[,NAME...]",
                        help="only the programs whose name contains one of these (e.g. "
                        "Walker2d-v5, or Walker2d-v5-sac-seeds0-1); with --plan and --commands too")
    parser.add_argument("--commands", action="store_true",
                        help="print each (selected) program's own command line, as one runs it "
                        "by hand (at its pinned commit where it has one), and exit")
    args = parser.parse_args(argv)
    try:
        chosen = selected(tasks, args.only)
    except ValueError as err:
        parser.exit(2, f"error: {err}\n")
    if os.path.abspath(args.results) != os.path.abspath(results):
        # another results directory (an empty one: a rerun from scratch) still estimates
        # from the committed results' recorded wall times
        reference = ((results, tasks), *(reference or ()))
    if args.plan or args.commands:
        try:
            print(by_hand(chosen, results) if args.commands else
                  plan(chosen, args.results, args.runs, args.finish_by, reference=reference),
                  flush=True)
        except BrokenPipeError:  # `--plan | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    os.makedirs(args.runs, exist_ok=True)
    with open(os.path.join(args.runs, "campaign.log"), "a") as log:
        reports = [([sys.executable, script, option, args.results], by_hand)
                   for script, by_hand, option in ((report_script, report, "--results"), *more_reports)]
        return Campaign(chosen, args.results, args.runs, log, args.commit, name=name,
                        report=report, lock=LOCK, reports=reports,
                        finish_by=args.finish_by, reference=reference,
                        analyses=[([sys.executable, script], name) for script, name in analyses]).run()


def _finish_by_arg(text: str) -> float:
    try:
        return finish_by_time(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def main(argv: list[str] | None = None) -> int:
    """`python experiments/campaigns/campaign.py --brax-worker ENV SEED STEPS OUT`: one seed of Brax's
    SAC (what `Campaign` starts for a `BraxRun`)."""
    argv = sys.argv[1:] if argv is None else argv
    usage = ("usage: python experiments/campaigns/campaign.py --brax-worker ENV SEED STEPS OUT (the "
             "campaigns themselves: mujoco_campaign.py, ablations_campaign.py, gym_campaign.py)")
    if argv in (["-h"], ["--help"]):
        print(usage)
        return 0
    if argv[:1] != ["--brax-worker"] or len(argv) != 5:
        print(usage, file=sys.stderr)
        return 2
    env_name, seed, steps, out = argv[1:5]
    return brax_worker(env_name, int(seed), int(steps), out)


if __name__ == "__main__":
    sys.exit(main())
