"""Where a learning env step's time goes: per-op times of our compiled chunk and of Brax's SAC
training epoch, from XLA's own per-op trace events, grouped by what the ops compute.

    python experiments/benchmarks/profile_step.py                         # ours sac, catsac; Brax's SAC
    python experiments/benchmarks/profile_step.py --trainers sac --steps 500

Each trainer runs in its own process on `ant` (MJX), 1 env, 1 seed, 1 update per env step,
float32, Table 2's networks and batch: it trains past `learning_starts`, times `--repeats`
untraced chunks of `--steps` learning steps, then traces one more with `jax.profiler`. XLA's
CPU runtime records one event per executed op (thunk); an op's self time is its duration
less that of the ops nested in it (a loop or a branch holds its body's ops). The ops are
named back to what they compute through the optimised HLO that `--xla_dump_to` writes: each
op's `op_name` metadata is the JAX call path (`.../jvp(critic_loss)/dot_general`), which the
groups below match. The traced step is slower than an untraced one (the events cost ~1 us
an op); the table gives both, and the shares are of the traced time.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
import subprocess
import sys
import tempfile
import time

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments import machine, revision

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

def _lines(path: str, first: str, last: str) -> str:
    """A regex alternation of the line numbers from the line holding `first` to the one
    holding `last` in catsac_jax/`path` (so that the groups follow the code as it moves)."""
    text = open(os.path.join(REPO, "catsac_jax", path)).read().splitlines()
    a = next(i for i, line in enumerate(text, 1) if first in line)
    b = next(i for i, line in enumerate(text, 1) if i >= a and last in line)
    return "(" + "|".join(str(i) for i in range(a, b + 1)) + ")$"


# (group, pattern on one frame "file:function:line" of an op's Python stack), tried on the
# frames from the innermost out: the first frame that any pattern matches names the group
# (patterns in this order for that frame). Gradients carry their forward code's frames. The
# `brax/` patterns name Brax's SAC's parts.
_UPDATE = "learner\\.py:update:"
GROUPS = [
    ("X-RND training (every 1000 steps)",
     r"learner\.py:train_curiosity:|curiosity\.py:(xrnd|rnd)_loss"),
    ("curiosity cache refresh (every 1000 steps)",
     r"loop/__init__\.py:refresh_cache:|learner\.py:refresh_statistics:"),
    ("curiosity of new / sampled states",
     r"learner\.py:(curiosity_of|normalised_curiosity):|loop/__init__\.py:_store_and_learn:"
     + _lines("loop/__init__.py", "cache = ts.cache", "ts = ts.replace(buffer=buffer.add")),
    ("temperature table", r"temperature\.py:|sac/losses\.py:.*alpha_loss"),
    ("critic loss + grad", r"(?<!sac/)losses\.py:critic_loss:|sac/losses\.py:.*critic_loss"),
    ("actor loss + grad", r"(?<!sac/)losses\.py:actor_loss:|sac/losses\.py:.*actor_loss"),
    ("critic target (a' ~ pi, target Q)",
     _UPDATE + _lines("algo/learner.py", "# Critic (Eq. 2-3)", "(critic_loss, critic_info), critic_grads")
     + r"|losses\.py:critic_target:"),
    ("Adam + Polyak", r"optim\.py:|optax/|training/gradients\.py:|"
     + _UPDATE + _lines("algo/learner.py", "critic_params, critic_opt = optim.step",
                        "k = temperature.level_index")),
    ("update metrics", _UPDATE + _lines("algo/learner.py", "k = temperature.level_index",
                                        "return new_state, metrics")),
    ("buffer sample + gather", r"buffer\.py:(sample_indices|gather|sample):"
     r"|loop/__init__\.py:_updates\.<locals>\.one:|replay_buffers\.py:.*sample"),
    ("buffer write", r"buffer\.py:add:|replay_buffers\.py:.*insert"),
    ("acting (policy forward, random phase)",
     r"loop/__init__\.py:_act|learner\.py:policy_action:|acting\.py:"),
    ("env step + resets", r"catsac_jax/envs/(__init__|gym)\.py:"
     r"|brax/(envs|mjx|generalized|positional|spring)/|mujoco/mjx/"),
    ("divergence checks, chunk summary",
     r"loop/__init__\.py:(_all_finite|_first_nonfinite|_masked_mean|train_chunk):"),
    ("SAC update: the rest", _UPDATE + r"|loop/__init__\.py:_updates:|sac/train\.py:"),
]
# A loop's or branch's own time (its duration less its nested ops' on the same thread) holds
# what runs on other threads meanwhile and the copies of its operands: not one part's cost.
CONTROL = "control flow: loops' and branches' own time"
CONTROL_KINDS = ("while", "cond", "conditional", "call")
CADENCE = {g for g, _ in GROUPS if "every 1000 steps" in g}  # amortised over the 1000 steps
OTHER = "other"


# ---------------------------------------------------------------- HLO metadata

def _frames(lines: list[str]) -> dict[int, str]:
    """stack_frame_id -> its Python stack, innermost first, "file:function:line" joined by
    " < ", from the FileNames / FunctionNames / FileLocations / StackFrames tables that lead an
    HLO module's text. (A frame's printed parent_frame_id is its parent's id plus one.)"""
    files, functions, locations, parents = {}, {}, {}, {}
    section = None
    for line in lines[1:]:
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = line
            continue
        if not line.strip():
            continue
        m = re.match(r"(\d+) (.*)", line)
        if not m or section is None:
            break
        i, rest = int(m.group(1)), m.group(2)
        if section == "FileNames":
            files[i] = "/".join(rest.strip('"').split("/")[-3:])
        elif section == "FunctionNames":
            functions[i] = rest.strip('"')
        else:
            fields = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}
            if section == "FileLocations":
                locations[i] = (f"{files[fields['file_name_id']]}:"
                                f"{functions[fields['function_name_id']]}:{fields['line']}")
            else:
                parents[i] = (fields["file_location_id"], fields.get("parent_frame_id", 0) - 1)
    stacks: dict[int, str] = {}

    def stack(start: int) -> str:
        frame = start
        if start not in stacks:
            chain, seen = [], set()
            while frame in parents and frame not in seen:
                seen.add(frame)
                location, parent = parents[frame]
                chain.append(locations[location])
                frame = parent
            stacks[start] = " < ".join(chain)
        return stacks[start]

    return {frame: stack(frame) for frame in parents}


def op_stacks(dump_dir: str, module: str) -> dict[str, str]:
    """op name -> its Python stack (and JAX op_name), from the optimised HLO of `module`
    that --xla_dump_to wrote. A fusion or a called computation takes its root's. XLA's
    rewrites drop the metadata of some ops (the networks' matmuls among them): those take
    the stack of the nearest op they read from, else of the nearest that reads them."""
    files = glob.glob(os.path.join(dump_dir, f"{module}.*after_optimizations.txt"))
    if not files:
        return {}
    lines = open(files[0]).read().splitlines()
    frames = _frames(lines)
    own, calls, roots, operands = {}, {}, {}, {}
    computations = set()
    computation = None
    for line in lines:
        head = re.match(r"^(?:ENTRY )?%([\w.\-]+) \(", line)
        if head:
            computation = head.group(1)
            computations.add(computation)
            continue
        m = re.match(r"^\s*(ROOT )?%([\w.\-]+) = (.*)", line)
        if not m:
            continue
        name, rest = m.group(2), m.group(3)
        frame = re.search(r"stack_frame_id=(\d+)", rest)
        op_name = re.search(r'op_name="([^"]*)"', rest)
        text = frames.get(int(frame.group(1)), "") if frame else ""
        if op_name:
            text = f"{text} | {op_name.group(1)}"
        own[name] = text
        operands[name] = re.findall(r"%([\w.\-]+)", rest.split(" metadata=")[0])
        called = re.search(r"calls=%([\w.\-]+)", rest)
        if called:
            calls[name] = called.group(1)
        if m.group(1) and computation:
            roots[computation] = name
    stacks = {name: (own.get(roots.get(calls.get(name)), "") or text) for name, text in own.items()}
    users = collections.defaultdict(list)
    for name, ops in operands.items():
        operands[name] = [op for op in ops if op not in computations and op in own]
        for op in operands[name]:
            users[op].append(name)

    def nearest(name: str, links: dict, depth: int = 4) -> str:
        frontier, seen = [name], {name}
        for _ in range(depth):
            frontier = [n for f in frontier for n in links.get(f, ()) if n not in seen]
            seen.update(frontier)
            found = next((stacks[n] for n in frontier if stacks.get(n)), "")
            if found:
                return found
        return ""

    return {name: stack or nearest(name, operands) or nearest(name, users)
            for name, stack in stacks.items()}


def group_of(stack: str, op: str = "") -> str:
    """The op's group: the curiosity update's parts where any frame lies in them (their Adam
    steps too); else a loop or branch's own time; else the innermost frame's group."""
    frames = stack.split(" | ")[0].split(" < ")
    for group, pattern in GROUPS:
        if group in CADENCE and any(re.search(pattern, frame) for frame in frames):
            return group
    if re.sub(r"[.\d]+$", "", op) in CONTROL_KINDS:
        return CONTROL
    for frame in frames:
        for group, pattern in GROUPS:
            if re.search(pattern, frame):
                return group
    return OTHER


def self_times(events: list[dict]) -> dict[str, float]:
    """Self time (us) per op name: each event's duration less its nested events' (same thread)."""
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[e["tid"]].append(e)
    total = collections.Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack: list[list] = []  # [end, name, self]
        for e in evs:
            while stack and e["ts"] >= stack[-1][0]:
                _, name, own = stack.pop()
                total[name] += own
            if stack:
                stack[-1][2] -= e["dur"]
            stack.append([e["ts"] + e["dur"], e["name"], e["dur"]])
        for _, name, own in stack:
            total[name] += own
    return dict(total)


def read_trace(trace_dir: str) -> dict[str, list[dict]]:
    """Op events per HLO module ("module_0278.jit__fun", the name of its --xla_dump_to
    files) from the XSpace file `jax.profiler.trace` wrote (read whole: its trace-viewer
    JSON stops at a million events)."""
    from jax.profiler import ProfileData

    paths = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        raise SystemExit(f"no trace written under {trace_dir}")
    modules = collections.defaultdict(list)
    for plane in ProfileData.from_file(paths[0]).planes:
        for tid, line in enumerate(plane.lines):
            for e in line.events:
                stats = dict(e.stats)
                if "hlo_op" in stats and "hlo_module" in stats:
                    module = f"module_{int(stats.get('program_id', 0)):04d}.{stats['hlo_module']}"
                    modules[module].append(
                        {"tid": (plane.name, tid), "ts": e.start_ns / 1000,
                         "dur": e.duration_ns / 1000, "name": e.name})
    return modules


def summarise(events: list[dict], dump_dir: str, module: str, steps: int,
              cadence_steps: int) -> dict:
    """ms per env step, per group, per op kind, and the heaviest ops with their stacks. The
    traced chunk of `steps` steps holds at most one curiosity update: its groups (CADENCE)
    are amortised over the `cadence_steps` steps it serves."""
    own = self_times(events)
    stacks = op_stacks(dump_dir, module)
    groups, kinds = collections.Counter(), collections.Counter()
    per_step = {}
    for name, us in own.items():
        group = group_of(stacks.get(name, ""), name)
        ms = us / 1000 / (cadence_steps if group in CADENCE else steps)
        per_step[name] = ms
        groups[group] += ms
        kinds[re.sub(r"[.\d]+$", "", name)] += ms
    top = sorted(per_step.items(), key=lambda kv: -kv[1])[:25]
    return {"groups": dict(groups), "kinds": dict(kinds), "ops": len(own),
            "amortised_ms_per_step": sum(groups.values()),
            "top": [(name, ms, group_of(stacks.get(name, ""), name), stacks.get(name, ""))
                    for name, ms in top]}


# ---------------------------------------------------------------- workers

def _learning_config(algo: str, steps: int, learning_starts: int):
    from catsac_jax.config import Config, resolve

    return resolve(Config(env="ant", backend="mjx", algo=algo, seeds=1, eval_every=steps,
                          learning_starts=learning_starts, total_steps=learning_starts + 100_000))


def worker_ours(args) -> dict:
    import jax

    from catsac_jax import envs
    from catsac_jax.host import programs

    cfg = _learning_config(args.trainer, args.steps, args.learning_starts)
    env = envs.make(cfg.env, cfg.backend)
    progs = programs.build(cfg, env)
    inputs = programs.run_inputs(cfg, progs)
    shapes = programs.abstract_state(progs, inputs)
    chunk, _ = programs.compile_all(progs, shapes)
    state = jax.jit(progs.init, out_shardings=progs.per_seed)(*inputs)
    t = jax.device_put(jax.numpy.int32(0), progs.shared)
    period = cfg.curiosity_update_every  # CAT-SAC's curiosity cadence; the timing windows' length

    def advance(steps: int) -> None:
        nonlocal state, t
        for _ in range(steps // args.steps):
            state, t, summary = chunk(state, t)
        jax.block_until_ready(t)

    advance(args.learning_starts + period)  # the random phase, then a warm period of learning
    walls = []
    for _ in range(args.repeats):  # whole periods, so that CAT-SAC's one curiosity update counts
        start = time.perf_counter()
        advance(period)
        walls.append(time.perf_counter() - start)
    advance(period - args.steps)  # the traced chunk ends where the next curiosity update falls
    with jax.profiler.trace(args.trace_dir):
        start = time.perf_counter()
        advance(args.steps)
        traced = time.perf_counter() - start
    return {"ms_per_step": 1000 * sorted(walls)[len(walls) // 2] / period,
            "traced_ms_per_step": 1000 * traced / args.steps, "cadence_steps": period}


def worker_brax(args) -> dict:
    import functools

    import jax
    import jax._src.api as jax_api

    if not hasattr(jax, "device_put_replicated"):  # removed from jax; brax 0.14 still calls it
        jax.device_put_replicated = jax_api.device_put_replicated
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from catsac_jax import envs

    # As many steps timed as ours; the first epoch compiles, the last is traced.
    epochs = 10 * args.repeats + 2
    sps = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
        if len(sps) == epochs - 1:  # the next epoch is the traced one
            jax.profiler.start_trace(args.trace_dir)

    sac.train(
        environment=envs.make("ant", "mjx"), num_timesteps=args.learning_starts + args.steps * epochs,
        episode_length=1000, num_envs=1, num_eval_envs=1, learning_rate=3e-4, discounting=0.99,
        batch_size=256, num_evals=epochs + 1, min_replay_size=args.learning_starts,
        max_replay_size=1_000_000, grad_updates_per_step=1, deterministic_eval=True, seed=0,
        max_devices_per_host=1, progress_fn=progress,
        network_factory=functools.partial(sac_networks.make_sac_networks,
                                          hidden_layer_sizes=(256, 256)))
    jax.profiler.stop_trace()
    untraced = sorted(sps[1:-1])  # Brax's own training/sps, the compiling epoch left out
    return {"ms_per_step": 1000 / untraced[len(untraced) // 2],
            "traced_ms_per_step": 1000 / sps[-1]}


def _worker(args) -> None:
    result = (worker_brax if args.trainer == "brax" else worker_ours)(args)
    modules = read_trace(args.trace_dir)
    if args.trainer == "brax":  # the training epoch: what ran longest but the evaluation
        module = max((m for m in modules if "eval" not in m),
                     key=lambda m: sum(e["dur"] for e in modules[m]))
    else:
        module = max((m for m in modules if m.endswith(".jit_train_chunk")),
                     key=lambda m: len(modules[m]))
    result.update(summarise(modules[module], args.dump_dir, module, args.steps,
                            result.get("cadence_steps", args.steps)))
    print("RESULT " + json.dumps(result), flush=True)


def _spawn(trainer: str, args, work: str) -> dict:
    trace_dir, dump_dir = os.path.join(work, trainer, "trace"), os.path.join(work, trainer, "hlo")
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={dump_dir}"
                                      " --xla_dump_hlo_as_text").strip())
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", trainer, "--steps",
           str(args.steps), "--repeats", str(args.repeats), "--learning-starts",
           str(args.learning_starts), "--trace-dir", trace_dir, "--dump-dir", dump_dir]
    out = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True)
    lines = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"{trainer} failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


# ---------------------------------------------------------------- report

def table(results: dict[str, dict]) -> list[str]:
    names = list(results)
    lines = ["| ms per env step | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines.append("| untraced (median chunk) | " + " | ".join(
        f"{results[n]['ms_per_step']:.2f}" for n in names) + " |")
    lines.append("| traced | " + " | ".join(f"{results[n]['traced_ms_per_step']:.2f}"
                                            for n in names) + " |")
    lines.append("| traced, curiosity update amortised | " + " | ".join(
        f"{results[n]['amortised_ms_per_step']:.2f}" for n in names) + " |")
    groups = sorted({g for r in results.values() for g in r["groups"]},
                    key=lambda g: -max(r["groups"].get(g, 0) for r in results.values()))
    for g in groups:
        lines.append(f"| {g} | " + " | ".join(f"{results[n]['groups'].get(g, 0):.3f}"
                                             for n in names) + " |")
    lines += ["", "By op kind (XLA's op names without their number):", "",
              "| op kind | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    kinds = sorted({k for r in results.values() for k in r["kinds"]},
                   key=lambda k: -max(r["kinds"].get(k, 0) for r in results.values()))
    for k in kinds[:20]:
        lines.append(f"| {k} | " + " | ".join(f"{results[n]['kinds'].get(k, 0):.3f}"
                                             for n in names) + " |")
    for n in names:
        lines += ["", f"Heaviest ops of {n} (ms per step, JAX call path):", ""]
        lines += [f"- `{op}` {ms:.3f} ({group}): `{stack.split(' < ')[0]}`"
                  for op, ms, group, stack in results[n]["top"][:15]]
    return lines


def main() -> None:
    commit = revision.stamp()  # the code that makes the figures: taken before they are made
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trainers", nargs="+", default=["sac", "catsac", "brax"],
                        choices=["sac", "catsac", "brax"])
    parser.add_argument("--steps", type=int, default=100,
                        help="learning steps per chunk (and traced); divides 1000")
    parser.add_argument("--repeats", type=int, default=3,
                        help="untraced periods of 1000 learning steps timed")
    parser.add_argument("--learning-starts", type=int, default=5000)
    parser.add_argument("--out", help="also write the tables to this markdown file")
    parser.add_argument("--keep", help="keep the traces and HLO dumps in this directory")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--trace-dir", help=argparse.SUPPRESS)
    parser.add_argument("--dump-dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    from catsac_jax.config import Config  # no JAX import: the workers start JAX themselves

    period = Config().curiosity_update_every
    if args.steps < 1 or period % args.steps:
        parser.error(f"--steps must divide curiosity_update_every ({period}), e.g. 100")
    if args.worker:
        args.trainer = args.worker
        _worker(args)
        return
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or tmp
        results = {}
        for trainer in args.trainers:
            results[trainer] = _spawn(trainer, args, work)
            print(f"{trainer}: {results[trainer]['ms_per_step']:.2f} ms per env step", flush=True)
    stamp = (f"_Made by `python experiments/benchmarks/profile_step.py {' '.join(sys.argv[1:])}`, commit "
             f"{commit}, {time.strftime('%Y-%m-%d')}, {machine.cpu_kind()}, {os.cpu_count()} "
             "CPUs; ant/mjx, 1 seed, 1 env, float32, learning from step 5000; ms per env step "
             "(untraced: median of 1000-step periods; traced: one chunk with XLA's per-op "
             "events on, its ops' own times summed by group)._")
    text = "\n".join([stamp, ""] + table(results))
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
