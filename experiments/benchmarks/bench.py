"""Side-by-side speed benchmark: Brax's SAC trainer vs our `algo=sac` and `algo=catsac`.

Every trainer run is its own subprocess (so compile time and peak RSS are its own), and the
runs alternate A B C A B C ... so that the machine's drift hits all alike. All runs: env=ant
backend=mjx, 1 env, one gradient update per env step, batch 256, 2x256 MLPs, lr 3e-4, buffer
1e6, the same learning_starts and an evaluation (one episode: neither side's env-steps/s
counts it) every 1000 env steps. Brax's SAC runs twice: on our env wrapper (the reference of
the ratios) and on `brax.envs.get_environment`'s env, as its users write it. The workers
share a compilation cache that starts empty, so each trainer compiles once.

Steady-state env-steps/s is the median over the 1000-step training epochs (chunks) that lie
entirely past learning_starts; it excludes compilation and evaluation on both sides (Brax
reports it as `training/sps`). Compile time: ours is the ahead-of-time compilation of the
chunk and evaluation programs; Brax's is the excess of its first epoch over a steady one.

By default (`make bench`) the trainers in both precisions (on every CPU: which is faster
differs by CPU kind) with the precision probe's verdict, time to a result (whole processes:
cold and warm compilation cache, a resume, an evaluate, a render) and N seeds as one program
against N processes, 2 alternating repeats each: ~1 hour on a 2-core AMD EPYC. A trainer run
that lost over 1% of its CPU time to steal is run again once; the time and sweeps sections
report each run's steal instead (a rerun would not repeat the same conditions).

    python experiments/benchmarks/bench.py       # the default sections, into experiments/results/bench.md
    python experiments/benchmarks/bench.py --sections all       # every section
    python experiments/benchmarks/bench.py --sections trainers flops --repeats 3 --precisions float32 bfloat16
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from catsac_jax.config import PRECISIONS  # no JAX import: the workers start JAX themselves
from experiments import machine, revision

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(REPO, "experiments", "results", "bench.md")


# ---------------------------------------------------------------- workers (one run each)

# Evaluation episodes per evaluation in the trainer runs: neither side's env-steps/s counts
# evaluation, so one episode (not ten) keeps the runs short.
EVAL_EPISODES = 1


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker_brax(args) -> dict:
    import jax
    import jax._src.api as jax_api

    if not hasattr(jax, "device_put_replicated"):  # removed from jax; brax 0.14 still calls it
        jax.device_put_replicated = jax_api.device_put_replicated
    import functools

    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    from catsac_jax import enable_compilation_cache, envs

    enable_compilation_cache()
    if args.brax_env == "native":  # as a Brax user writes it (its observation_size resets)
        from brax import envs as brax_envs
        env = brax_envs.get_environment("ant", backend="mjx")
    else:  # our envs.make wrapper, whose observation size is read once
        env = envs.make("ant", "mjx")
    epochs = args.learning_chunks
    sps, walltime = [], []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            walltime.append(float(metrics["training/walltime"]))

    start = time.time()
    sac.train(
        environment=env, num_timesteps=args.learning_starts + 1000 * epochs, episode_length=1000,
        num_envs=1, num_eval_envs=EVAL_EPISODES, learning_rate=3e-4, discounting=0.99,
        batch_size=256,
        num_evals=epochs + 1, min_replay_size=args.learning_starts, max_replay_size=1_000_000,
        grad_updates_per_step=1, deterministic_eval=True, seed=0,
        max_devices_per_host=1,  # what a Brax user gets here: one CPU device
        network_factory=functools.partial(sac_networks.make_sac_networks,
                                          hidden_layer_sizes=(256, 256)),
        progress_fn=progress,
    )
    steady = statistics.median(sps[1:]) if len(sps) > 1 else sps[0]
    first_epoch_s = 1000.0 / sps[0]
    return {"sps": steady, "compile_s": max(first_epoch_s - 1000.0 / steady, 0.0),
            "peak_rss_mib": _peak_rss_mib(), "wall_s": time.time() - start, "epochs_sps": sps}


def worker_ours(args) -> dict:
    from catsac_jax import enable_compilation_cache, train
    from catsac_jax.config import Config
    from catsac_jax.host import cli

    enable_compilation_cache()
    extra, given = cli.parse_args(args.set)
    overrides = {k: getattr(extra, k) for k in given}
    every = args.eval_every
    total = (-(-args.learning_starts // every) + args.learning_chunks) * every
    start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Config(**{**overrides, "env": args.env, "backend": "mjx", "algo": args.algo,
                        "seeds": args.seeds, "total_steps": total,
                        "eval_episodes": EVAL_EPISODES,
                        "learning_starts": args.learning_starts, "eval_every": every,
                        "checkpoint_every": total, "run_dir": os.path.join(tmp, "run")})
        result = train.run(cfg, progress=False)
    seed0 = [r for r in result.rows if int(r["seed"]) == cfg.seed]
    steady = [float(r["env_steps_per_s"]) for r in seed0
              if int(r["step"]) - every >= args.learning_starts]
    return {"sps": statistics.median(steady), "compile_s": result.compile_s, "devices": result.devices,
            "peak_rss_mib": _peak_rss_mib(), "wall_s": time.time() - start,
            "epochs_sps": [float(r["env_steps_per_s"]) for r in seed0]}


def worker_flops(args) -> dict:
    """FLOPs of one update (XLA's cost analysis) and this CPU's matmul GFLOP/s."""
    import jax
    import jax.numpy as jnp

    from catsac_jax.algo import learner
    from catsac_jax.algo.transition import Transition
    from catsac_jax.config import Config
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()  # the devices a run gets

    obs_dim, act_dim, batch = 27, 8, 256

    def transitions(key, shape):
        k = jax.random.split(key, 4)
        return Transition(jax.random.normal(k[0], shape + (obs_dim,)),
                          jnp.tanh(jax.random.normal(k[1], shape + (act_dim,))),
                          jax.random.normal(k[2], shape), jax.random.normal(k[3], shape + (obs_dim,)),
                          jnp.zeros(shape, bool), jnp.zeros(shape, bool))

    out = {}
    for algo in ("sac", "catsac"):  # FLOPs do not depend on the precision
        for cache in ("batch", "buffer"):
            if algo == "sac" and cache == "buffer":
                continue
            state = learner.init(Config(algo=algo), obs_dim, act_dim, jax.random.PRNGKey(0))
            b = transitions(jax.random.PRNGKey(1), (batch,))
            cached = None
            if algo == "catsac" and cache == "buffer":
                cached = (jnp.zeros((batch,)), jnp.zeros((batch,)))
            compiled = jax.jit(learner.update).lower(state, b, cached).compile()
            analysis = compiled.cost_analysis()
            analysis = analysis[0] if isinstance(analysis, list) else analysis
            out[f"{algo}_{cache}_update_gflop"] = float(analysis["flops"]) / 1e9
        if algo == "catsac":
            batches = transitions(jax.random.PRNGKey(2), (100, batch))
            compiled = jax.jit(learner.curiosity_update).lower(state, batches).compile()
            analysis = compiled.cost_analysis()
            analysis = analysis[0] if isinstance(analysis, list) else analysis
            out["catsac_curiosity_update_gflop"] = float(analysis["flops"]) / 1e9

    # Attainable matmul throughput at the update's shapes (rows x in -> out), and of the
    # 256-row one on every device at once (a leading device axis, as sharded seeds run).
    reps = 200

    def chained_matmuls(precision):
        compute = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[precision]

        @jax.jit
        def run(a, w):
            def body(x, _):
                y = jnp.matmul(x.astype(compute), w.astype(compute),
                               preferred_element_type=jnp.float32)
                # Every entry of y feeds the next step (a slice would let XLA shrink the dot).
                return x + 1e-3 * jnp.mean(y, axis=-1, keepdims=True), None

            return jax.lax.scan(body, a, None, length=reps)[0]

        return run

    def gflops(lead, m, k, n, place=lambda x: x, precision="float32"):
        a = place(jax.random.normal(jax.random.PRNGKey(3), lead + (m, k)))
        w = place(jax.random.normal(jax.random.PRNGKey(4), lead + (k, n)) * 0.01)
        run = chained_matmuls(precision)
        jax.block_until_ready(run(a, w))
        times = []
        for _ in range(5):
            t = time.perf_counter()
            jax.block_until_ready(run(a, w))
            times.append(time.perf_counter() - t)
        return math.prod(lead) * 2 * m * k * n * reps / statistics.median(times) / 1e9

    # The update's own shapes (batch rows x in -> out: ant's inputs 27 + 8, hidden 256, the
    # actor's 16 outputs) and 512 rows for contrast; bfloat16 = bf16 inputs, f32 accumulation.
    shapes = [(256, 256, 256), (512, 256, 256), (256, 35, 256), (256, 256, 16)]
    out["matmul_gflops"] = {
        precision: {f"{m}x{k}x{n}": gflops((), m, k, n, precision=precision) for m, k, n in shapes}
        for precision in PRECISIONS}
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    devices = jax.device_count()
    over_devices = NamedSharding(jax.sharding.Mesh(jax.devices(), ("d",)), P("d"))
    out["devices"] = devices
    out["matmul_all_devices_gflops"] = {
        precision: gflops((devices,), 256, 256, 256, lambda x: jax.device_put(x, over_devices),
                          precision) for precision in PRECISIONS}
    return out


def worker_eval(args) -> dict:
    """Seconds of one evaluation (eval_episodes deterministic episodes in parallel, the
    untrained policy of seed 0) and per evaluation step, the compiled program alone."""
    import jax

    from catsac_jax import envs, loop
    from catsac_jax.algo import learner
    from catsac_jax.config import Config, resolve
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()
    cfg = resolve(Config(env=args.env, algo=args.algo, buffer_size=1000))  # the buffer is unused
    env = envs.from_config(cfg)
    spec = loop.LoopSpec.from_config(cfg)
    state = jax.jit(jax.vmap(lambda k: loop.init(cfg, env, k)))(loop.seed_keys(0, 1))

    @jax.jit
    def evaluation(state, t):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(state.eval_key)
        policy = lambda obs: jax.vmap(learner.policy_action)(state.learner, obs)  # noqa: E731
        return envs.evaluate(env, policy, keys, spec.eval_episodes, spec.episode_length)

    jax.block_until_ready(evaluation(state, 0))  # compiled and run once
    seconds, steps = [], []
    for t in range(1, args.eval_repeats + 1):
        start = time.perf_counter()
        _, taken = jax.block_until_ready(evaluation(state, t))
        seconds.append(time.perf_counter() - start)
        steps.append(int(taken))
    return {"eval_s": statistics.median(seconds),
            "ms_per_step": statistics.median(1000 * s / n for s, n in zip(seconds, steps, strict=True)),
            "steps": steps}


def worker_envstep(args) -> dict:
    """ms per env step of the env alone in a compiled scan (1 env, random actions in [-1, 1],
    auto-reset), the program compiled and run once first."""
    import jax
    import jax.numpy as jnp

    from catsac_jax import envs
    from catsac_jax.config import Config, resolve
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()
    cfg = resolve(Config(env=args.env))
    env = envs.from_config(cfg)
    steps = 1000

    @jax.jit
    def run(key):
        def body(state, k):
            k_act, k_reset = jax.random.split(k)
            action = jax.random.uniform(k_act, (1, env.action_size), jnp.float32, -1.0, 1.0)
            state, transition, _, _ = envs.step(env, state, action, k_reset[None],
                                                cfg.episode_length)
            return state, transition.reward
        return jax.lax.scan(body, envs.reset(env, key, 1), jax.random.split(key, steps))[1]

    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    times = []
    for i in range(1, args.eval_repeats + 1):
        start = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(i)))
        times.append((time.perf_counter() - start) * 1000 / steps)
    return {"ms_per_step": statistics.median(times), "runs": times,
            "obs": env.observation_size, "act": env.action_size}


def worker_probe(args) -> dict:
    """precision_probe's measurement of the trainers' shapes (ant, batch 256, 2x256), not
    cached, and what the whole probe cost (its two compilations included)."""
    from catsac_jax.host import precision_probe
    from catsac_jax.loop import sharding

    sharding.one_cpu_device_per_core()  # the devices a run gets
    import jax

    jax.devices()  # a run has started the backend before it probes: not the probe's cost
    shapes = precision_probe.Shapes.of_run(256, (256, 256), 27, 8)
    start = time.perf_counter()
    ratio = precision_probe._timed(shapes)
    whole = time.perf_counter() - start
    chosen, line = precision_probe.auto(ratio)
    return {"ratio": ratio, "probe_s": whole, "auto": chosen, "auto_line": line}


WORKERS = {"probe": worker_probe, "brax": worker_brax, "brax-native": worker_brax, "sac": worker_ours,
           "catsac": worker_ours, "flops": worker_flops, "eval": worker_eval,
           "envstep": worker_envstep}


# ---------------------------------------------------------------- driver

def _spawn(kind: str, args, **extra) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind,
           "--learning-starts", str(args.learning_starts),
           "--learning-chunks", str(args.learning_chunks)]
    extra.setdefault("eval-every", 1000)
    for key, value in extra.items():
        if key == "set":
            cmd += ["--set", *value] if value else []
        else:
            cmd += [f"--{key}", str(value)]
    for attempt in range(2):
        before = machine.cpu_ticks()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        steal = machine.steal_share(before, machine.cpu_ticks())
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            raise RuntimeError(f"{kind} worker failed:\n{proc.stderr[-3000:]}")
        if steal <= machine.STEAL_LIMIT or attempt == 1:
            break
        print(f"  {kind}: {steal:.1%} of the CPU time stolen, running it again", flush=True)
    return dict(json.loads(lines[-1][len("RESULT "):]), steal=steal)


def _flops_per_step(f: dict, algo: str) -> float:
    """GFLOP of one env step at one update per step (CAT-SAC: cached-curiosity update plus
    the curiosity update amortised over its 1000-step period)."""
    if algo == "sac":
        return f["sac_batch_update_gflop"]
    return f["catsac_buffer_update_gflop"] + f["catsac_curiosity_update_gflop"] / 1000


def _median(runs, key):
    return statistics.median(r[key] for r in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", choices=sorted(WORKERS))
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--env", default="ant", help="our workers' env (the gym section sets it)")
    parser.add_argument("--eval-repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--set", nargs="*", default=[])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--learning-starts", type=int, default=5000)
    parser.add_argument("--learning-chunks", type=int, default=3)
    parser.add_argument("--eval-every", type=int, default=1000)
    sections = ["trainers", "time", "sweeps", "flops", "seeds", "envs", "gym", "gym-env"]
    parser.add_argument("--sections", nargs="+", default=["trainers", "time", "sweeps"],
                        choices=sections + ["all"])
    parser.add_argument("--time-steps", type=int, default=TIME_STEPS,
                        help="the time section's run length (half random, half learning)")
    parser.add_argument("--sweep-seeds", nargs="+", type=int, default=[2],
                        help="the seed counts N of the sweeps section")
    parser.add_argument("--precisions", nargs="+", choices=PRECISIONS,
                        default=list(PRECISIONS),
                        help="ours in these precisions (Brax's SAC runs in float32); default "
                             "both, on every CPU: which is faster differs by CPU kind")
    parser.add_argument("--seed-counts", nargs="+", type=int, default=[1, 2, 3, 4, 8])
    parser.add_argument("--seed-algos", nargs="+", default=["sac", "catsac"],
                        choices=["sac", "catsac"])
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args()
    if "all" in args.sections:
        args.sections = sections

    if args.worker:
        args.algo = args.worker if args.worker in ("sac", "catsac") else args.algo
        args.brax_env = "native" if args.worker == "brax-native" else "wrapped"
        print("RESULT " + json.dumps(WORKERS[args.worker](args)), flush=True)
        return

    commit = revision.stamp()
    command = " ".join(["python experiments/benchmarks/bench.py", *sys.argv[1:]])
    stamp = (f"_Section made by `{command}`, commit "
             f"{commit}, {datetime.date.today()}, {machine.cpu_kind()} (amx_bf16 "
             f"{'yes' if machine.has_amx() else 'no'}), {os.cpu_count()} CPUs; "
             f"learning_starts {args.learning_starts}, {args.learning_chunks} timed 1000-step "
             f"epochs per run, {args.repeats} alternating repeats._")
    print(stamp, flush=True)
    # The workers share one compilation cache, empty at the start: each trainer's first run
    # compiles (its compile time is reported), its later runs load the programs.
    cache = tempfile.TemporaryDirectory(prefix="bench-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache.name
    lines, results = [], {}

    if "trainers" in args.sections:
        # (trainer, precision) in the order they alternate; Brax's SAC is float32 only, on our
        # env wrapper ("brax", the targets' reference) and on Brax's own env ("brax-native").
        kinds = [("brax", "float32"), ("brax-native", "float32")] + [
            (algo, p) for p in args.precisions for algo in ("sac", "catsac")]
        runs = {kind: [] for kind in kinds}
        for rep in range(args.repeats):
            for kind, precision in kinds:
                extra = ({} if kind.startswith("brax") else
                         {"algo": kind, "set": [f"precision={precision}"]})
                runs[kind, precision].append(_spawn(kind, args, **extra))
                print(f"  repeat {rep} {kind} {precision}: "
                      f"{runs[kind, precision][-1]['sps']:.1f} env-steps/s", flush=True)
        brax_sps = _median(runs["brax", "float32"], "sps")
        table = ["", "## Trainers side by side", "", stamp, "",
                 "| trainer | precision | env-steps/s | ratio to Brax | compile s (first run) "
                 "| peak RSS MiB "
                 "| runs (env-steps/s) | CPU steal (most of a run) |",
                 "|---|---|---|---|---|---|---|---|"]
        for (kind, precision), rs in runs.items():
            each = ", ".join(f"{r['sps']:.0f}" for r in rs)
            table.append(f"| {kind} | {precision} | {_median(rs, 'sps'):.1f} | "
                         f"{_median(rs, 'sps') / brax_sps:.2f}x | {rs[0]['compile_s']:.1f} | "
                         f"{_median(rs, 'peak_rss_mib'):.0f} | {each} | "
                         f"{max(r['steal'] for r in rs):.1%} |")
        table += ["", "Ratio to Brax: to Brax's SAC on our env wrapper (`brax`); `brax-native` is Brax's "
                  "SAC on `brax.envs.get_environment`'s env, as Brax users write it (its "
                  "observation_size runs a reset each time it is read, also inside Brax's trace). "
                  "Compile: the first run of each, with an empty compilation cache (the later "
                  "runs reuse it)."]
        for precision in args.precisions:
            overhead = (_median(runs["sac", precision], "sps")
                        / _median(runs["catsac", precision], "sps") - 1)
            first = args.learning_starts // 1000
            table.append(f"CAT-SAC overhead over our SAC in {precision}: {overhead:+.0%} per env "
                         f"step (steps {first}K-{first + args.learning_chunks}K: the buffer holds "
                         "few transitions to rescore).")
        if set(PRECISIONS) <= set(args.precisions):
            for algo in ("sac", "catsac"):
                speedup = (_median(runs[algo, "bfloat16"], "sps")
                           / _median(runs[algo, "float32"], "sps"))
                table.append(f"{algo}: bfloat16 / float32 env-steps/s {speedup:.2f}x.")
        probes = [_spawn("probe", args) for _ in range(args.repeats)]
        ratios = ", ".join(f"{p['ratio']:.2f}x" for p in probes)
        table.append(f"The precision probe (`catsac_jax.host.precision_probe`, these shapes, not "
                     f"cached): bfloat16 at {ratios} "
                     f"float32's speed, {statistics.median(p['probe_s'] for p in probes):.2f} s a "
                     f"probe (two small compilations included; once per CPU kind and shapes); "
                     f"{probes[-1]['auto_line']}.")
        lines += table
        print("\n".join(table), flush=True)
        results["trainers"] = runs

    if "flops" in args.sections:
        f = _spawn("flops", args)
        table = ["", "## FLOP bound", "", stamp, "",
                 "| quantity | value |", "|---|---|"]
        for key, value in f.items():
            if key.endswith("_gflop"):
                table.append(f"| {key} (XLA cost analysis) | {value:.3f} |")
        for precision, rates in f["matmul_gflops"].items():
            for shape, rate in rates.items():
                table.append(f"| matmul {shape} {precision} GFLOP/s | {rate:.0f} |")
            table.append(f"| matmul 256x256x256 {precision} on each of {f['devices']} devices at "
                         f"once, total GFLOP/s | {f['matmul_all_devices_gflops'][precision]:.0f} |")
        for (kind, precision), rs in results.get("trainers", {}).items():
            if kind == "brax":
                continue
            # The update's dominant shape, in the run's own precision, is the reference rate.
            rate = f["matmul_gflops"][precision]["256x256x256"]
            achieved = _flops_per_step(f, kind) * _median(rs, "sps")
            table.append(f"| {kind} {precision}: GFLOP/s achieved, 1 seed (update FLOPs x "
                         f"env-steps/s) | {achieved:.0f} ({achieved / rate:.0%} of the "
                         f"256x256x256 {precision} matmul) |")
        lines += table
        print("\n".join(table), flush=True)
        results["flops"] = f

    if "seeds" in args.sections:
        # Default devices (one per run up to one per core, the runs padded to fill them) and,
        # for contrast, the largest seed count on one device.
        table = ["", "## Vmapped seeds (ours)", "", stamp, "",
                 "| algo | precision | seeds | devices | env-steps/s per seed | aggregate "
                 "| aggregate / 1 seed | GFLOP/s (share of all-device matmul) |",
                 "|---|---|---|---|---|---|---|---|"]
        f = results.get("flops")
        for precision in args.precisions:
            for algo in args.seed_algos:
                base = None
                plan = [(k, 0) for k in args.seed_counts] + [(max(args.seed_counts), 1)]
                for k, devices in plan:
                    r = _spawn(algo, args, algo=algo, seeds=k,
                               set=[f"devices={devices}", f"precision={precision}"])
                    base = base or r["sps"] * k
                    efficiency = ""
                    if f:
                        rate = _flops_per_step(f, algo) * r["sps"] * k
                        all_devices = f["matmul_all_devices_gflops"][precision]
                        efficiency = f"{rate:.0f} ({rate / all_devices:.0%})"
                    table.append(f"| {algo} | {precision} | {k} | {r['devices']} | {r['sps']:.1f} | "
                                 f"{r['sps'] * k:.1f} | {r['sps'] * k / base:.2f}x | {efficiency} |")
                    print(table[-1], flush=True)
        lines += table

    if "envs" in args.sections:
        # eval_every = 1024 so that every num_envs divides a chunk.
        table = ["", "## Vectorised envs (ours, 1 seed, eval_every 1024)", "", stamp, "",
                 "| algo | num_envs | updates_per_step | env-steps/s | updates/s |",
                 "|---|---|---|---|---|"]
        for algo in ("sac", "catsac"):
            for n in (1, 16, 128):
                for ups in sorted({n, 1}):
                    r = _spawn(algo, args, algo=algo, **{"eval-every": 1024},
                               set=[f"num_envs={n}", f"updates_per_step={ups}"])
                    table.append(f"| {algo} | {n} | {ups} | {r['sps']:.1f} | "
                                 f"{r['sps'] * ups / n:.1f} |")
                    print(table[-1], flush=True)
        lines += table

    if "time" in args.sections:
        lines += _time_section(args, stamp)
    if "sweeps" in args.sections:
        lines += _sweeps_section(args, stamp)
    if "gym" in args.sections:
        lines += _gym_section(args, stamp)
    if "gym-env" in args.sections:
        lines += _gym_env_section(args, stamp)

    write_sections(args.out, on_cpu("\n".join(lines), machine.cpu_kind()))
    cache.cleanup()


# ---------------------------------------------------------------- time to a result

# What a user types, as whole processes: training (ant, the paper's sizes and buffer, 1000
# random then 1000 learning steps, one evaluation episode after each 1000 steps; Brax's SAC
# evaluates before and after instead), a resume for 1000 steps more, an evaluation of 10
# episodes and a rendered page of the trained run.
TIME_STEPS = 2000


def _process(cmd: list[str], cache: str) -> dict:
    """Wall seconds of one whole process (start-up, imports, compilation, the work, exit) with
    `cache` as its compilation cache, and the CPU steal meanwhile (reported, not retried: a
    rerun would find its cache warm and its run directory taken); RuntimeError on failure."""
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache)
    before, start = machine.cpu_ticks(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[1:4])} failed:\n{proc.stderr[-3000:]}")
    return {"wall_s": wall, "steal": machine.steal_share(before, machine.cpu_ticks())}


def time_commands(run_dir: str, algo: str, steps: int = TIME_STEPS) -> dict[str, list[str]]:
    """Our commands of the section, as a user types them (run_dir absolute)."""
    py = [sys.executable, "-m"]
    train = [*py, "catsac_jax.train", "env=ant", "backend=mjx", f"algo={algo}", f"total_steps={steps}",
             f"learning_starts={steps // 2}", f"eval_every={steps // 2}", "eval_episodes=1",
             f"run_dir={run_dir}"]
    return {"train": train,
            "resume": [*py, "catsac_jax.train", f"resume={run_dir}", f"total_steps={steps + steps // 2}"],
            "evaluate": [*py, "catsac_jax.evaluate", run_dir, "episodes=10"],
            "render": [*py, "catsac_jax.render", run_dir, "format=html"]}


def brax_time_command(steps: int = TIME_STEPS) -> list[str]:
    return [sys.executable, os.path.abspath(__file__), "--worker", "brax-native",
            "--learning-starts", str(steps // 2), "--learning-chunks", "1"]


def _time_section(args, stamp: str) -> list[str]:
    """Time to a result, whole processes alternating: each round gives every trainer a fresh
    compilation cache (cold), runs it again on that cache (warm), then ours resumes, evaluates
    and renders the warm SAC run (each tool's first call on that cache)."""
    steps = args.time_steps
    rows = {}  # (what, trainer) -> runs
    for rnd in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="bench-time-") as tmp:
            for trainer in ("brax", "sac", "catsac"):
                cache = os.path.join(tmp, f"xla-{trainer}")
                for warmth in ("cold", "warm"):
                    if trainer == "brax":
                        cmd = brax_time_command(steps)
                    else:
                        run_dir = os.path.join(tmp, f"{trainer}-{warmth}")
                        cmd = time_commands(run_dir, trainer, steps)["train"]
                    rows.setdefault((f"train, {warmth} cache", trainer), []).append(_process(cmd, cache))
                    print(f"  round {rnd} {trainer} {warmth}: "
                          f"{rows[f'train, {warmth} cache', trainer][-1]['wall_s']:.1f} s", flush=True)
            ours = time_commands(os.path.join(tmp, "sac-warm"), "sac", steps)
            for tool in ("resume", "evaluate", "render"):
                rows.setdefault((tool, "sac"), []).append(_process(ours[tool], os.path.join(tmp, "xla-sac")))
                print(f"  round {rnd} {tool}: {rows[tool, 'sac'][-1]['wall_s']:.1f} s", flush=True)
    brax = {what: _median(rs, "wall_s") for (what, trainer), rs in rows.items() if trainer == "brax"}
    # the stamp without the trainers' run length: this section's own is in its paragraph
    stamp = stamp.split("; learning_starts")[0] + "._"
    table = ["", "## Time to a result", "", stamp, "",
             f"Whole processes, as a user runs them (start-up, imports, compilation, the work, "
             f"exit): ant on MJX at the paper's sizes (batch 256, 2x256 MLPs, buffer 1e6), "
             f"{steps // 2} random then {steps // 2} learning env steps, one evaluation episode "
             f"after each {steps // 2} (Brax's SAC: before and after; `brax.envs.get_environment`'s "
             f"env, one device), a checkpoint at the end (ours). Cold: an empty compilation cache; "
             f"warm: the cache the cold run filled. Then `resume=` for {steps // 2} steps more, "
             "`evaluate` (10 episodes) and `render` (an HTML page) of the warm SAC run, each on the "
             "SAC runs' cache. Medians of "
             f"{args.repeats} alternating rounds.", "",
             "| what | trainer | seconds | vs Brax's SAC | runs (s) | CPU steal (most) |",
             "|---|---|---|---|---|---|"]
    for (what, trainer), rs in rows.items():
        ratio = f"{_median(rs, 'wall_s') / brax[what]:.2f}x" if what in brax else ""
        each = ", ".join(f"{r['wall_s']:.1f}" for r in rs)
        name = {"brax": "Brax's SAC", "sac": "our SAC", "catsac": "our CAT-SAC"}[trainer]
        table.append(f"| {what} | {name} | {_median(rs, 'wall_s'):.1f} | {ratio} | {each} | "
                     f"{max(r['steal'] for r in rs):.1%} |")
    print("\n".join(table), flush=True)
    return table


# ---------------------------------------------------------------- one program or processes

def _spawn_at_once(kind: str, args, count: int, **extra) -> list[dict]:
    """`count` workers of `kind` started together (as a user starts one process per seed);
    their results. Output goes to files, so that no process waits on a full pipe."""
    procs = []
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        for i in range(count):
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind,
                   "--learning-starts", str(args.learning_starts),
                   "--learning-chunks", str(args.learning_chunks), "--eval-every", "1000"]
            for key, value in extra.items():
                cmd += [f"--{key}", str(value)]
            out, err = (open(os.path.join(tmp, f"{i}.{name}"), "w+") for name in ("out", "err"))
            procs.append((subprocess.Popen(cmd, stdout=out, stderr=err, text=True, cwd=REPO), out, err))
        results = []
        for proc, out, err in procs:
            proc.wait()
            out.seek(0), err.seek(0)
            lines = [ln for ln in out.read().splitlines() if ln.startswith("RESULT ")]
            stderr = err.read()
            out.close(), err.close()
            if proc.returncode != 0 or not lines:
                raise RuntimeError(f"{kind} worker failed:\n{stderr[-3000:]}")
            results.append(json.loads(lines[-1][len("RESULT "):]))
    return results


def sweep_processes(kind: str, args, seeds: int, cores: int, **extra) -> dict:
    """`seeds` one-seed processes, `cores` at a time (waves): aggregate env-steps/s (each
    wave's processes' steady rates summed, the waves averaged) and the whole sweep's wall
    seconds."""
    before, start = machine.cpu_ticks(), time.perf_counter()
    waves = []
    for first in range(0, seeds, cores):
        waves.append(_spawn_at_once(kind, args, min(cores, seeds - first), **extra))
    wall = time.perf_counter() - start
    full = [wave for wave in waves if len(wave) == len(waves[0])]  # a last, smaller wave runs alone
    aggregate = statistics.mean(sum(r["sps"] for r in wave) for wave in full)
    return {"aggregate": aggregate, "wall_s": wall,
            "steal": machine.steal_share(before, machine.cpu_ticks())}


def sweep_program(args, seeds: int, algo: str) -> dict:
    """Our `seeds=N` in one program (its devices as a run gets them)."""
    before, start = machine.cpu_ticks(), time.perf_counter()
    (r,) = _spawn_at_once(algo, args, 1, algo=algo, seeds=seeds)  # one attempt: its wall is one run's
    return {"aggregate": r["sps"] * seeds, "wall_s": time.perf_counter() - start,
            "steal": machine.steal_share(before, machine.cpu_ticks()), "devices": r["devices"]}


def _sweeps_section(args, stamp: str) -> list[str]:
    """N seeds as one vmapped program against N one-seed processes, as many at once as there
    are cores, ours and Brax's SAC; alternating rounds."""
    cores = os.cpu_count() or 1
    ways = [("our SAC, seeds=N in one program", lambda n: sweep_program(args, n, "sac")),
            ("our SAC, N one-seed processes", lambda n: sweep_processes("sac", args, n, cores, algo="sac")),
            ("Brax's SAC, N one-seed processes",
             lambda n: sweep_processes("brax-native", args, n, cores))]
    runs = {}
    for rnd in range(args.repeats):
        for n in args.sweep_seeds:
            for name, measure in ways:
                runs.setdefault((n, name), []).append(measure(n))
                print(f"  round {rnd} N={n} {name}: {runs[n, name][-1]['aggregate']:.1f} env-steps/s "
                      f"aggregate, {runs[n, name][-1]['wall_s']:.0f} s", flush=True)
    first = args.learning_starts // 1000
    table = ["", "## Seeds: one program or one process each", "", stamp, "",
             f"N seeds of ant SAC (float32, the trainers' setting) on {cores} cores: our `seeds=N` "
             f"as one vmapped program (sharded over its devices), against N one-seed processes "
             f"started {cores} at a time, ours and Brax's (`get_environment`'s env, one device "
             f"each). Aggregate: env-steps/s of all seeds together over steps {first}K-"
             f"{first + args.learning_chunks}K (processes: each wave's rates summed); wall: the "
             f"whole sweep, start-up and compilation included, round by round (one compilation "
             f"cache, shared: a way's first round compiles what no earlier section did, e.g. the "
             f"N-seed program). Medians of {args.repeats} alternating rounds.", "",
             "| N | way | aggregate env-steps/s | vs the best of the others | wall s per round "
             "| runs (aggregate) | CPU steal (most) |",
             "|---|---|---|---|---|---|---|"]
    for n in args.sweep_seeds:
        medians = {name: _median(runs[n, name], "aggregate") for name, _ in ways}
        for name, _ in ways:
            best_other = max(v for k, v in medians.items() if k != name)
            each = ", ".join(f"{r['aggregate']:.0f}" for r in runs[n, name])
            walls = ", ".join(f"{r['wall_s']:.0f}" for r in runs[n, name])
            table.append(f"| {n} | {name} | {medians[name]:.1f} | {medians[name] / best_other:.2f}x "
                         f"| {walls} | {each} | {max(r['steal'] for r in runs[n, name]):.1%} |")
    print("\n".join(table), flush=True)
    return table


GYM_PAIR = ("ant", "gym/Ant-v5")  # Brax's port on MJX, and Gymnasium's task on MuJoCo's C library
# The env alone, Brax's then Gymnasium's: Hopper's observation and action sizes agree (11, 3),
# Ant's do not (Brax's 27, Gymnasium's 105 with contact forces), and the networks grow with them.
GYM_ENV_PAIRS = ("ant", "gym/Ant-v5", "hopper", "gym/Hopper-v5")


def _gym_env_section(args, stamp: str) -> list[str]:
    """The env alone in the compiled loop, Brax's and Gymnasium's, alternating."""
    alone = {env: [] for env in GYM_ENV_PAIRS}
    for _ in range(args.repeats):
        for env in GYM_ENV_PAIRS:
            alone[env].append(_spawn("envstep", args, env=env, **{"eval-repeats": 5}))
            print(f"  {env}: {alone[env][-1]['ms_per_step']:.3f} ms per env step", flush=True)
    table = ["", "## The env alone: Gymnasium's MuJoCo beside Brax's", "", stamp, "",
             "1 env, random actions in [-1, 1], auto-reset, 1000 steps in a compiled scan (median "
             "of 5 per process, then of the alternating processes).", "",
             "| env | obs / action dims | ms per env step | gym / Brax |", "|---|---|---|---|"]
    for brax_env, gym_env in zip(GYM_ENV_PAIRS[::2], GYM_ENV_PAIRS[1::2], strict=True):
        base = _median(alone[brax_env], "ms_per_step")
        for env in (brax_env, gym_env):
            r, ms = alone[env][0], _median(alone[env], "ms_per_step")
            table.append(f"| {env} | {r['obs']} / {r['act']} | {ms:.3f} | {ms / base:.2f}x |")
    print("\n".join(table), flush=True)
    return table


def _gym_section(args, stamp: str) -> list[str]:
    """Our SAC and CAT-SAC on Brax's ant and Gymnasium's Ant-v5, alternating, float32; then
    the cost of one evaluation (10 episodes) of each, alternating."""
    kinds = [(env, algo) for algo in ("sac", "catsac") for env in GYM_PAIR]
    runs = {kind: [] for kind in kinds}
    evals = {env: [] for env in GYM_PAIR}
    for rep in range(args.repeats):
        for env, algo in kinds:
            runs[env, algo].append(_spawn(algo, args, algo=algo, env=env))
            print(f"  repeat {rep} {env} {algo}: {runs[env, algo][-1]['sps']:.1f} env-steps/s",
                  flush=True)
        for env in GYM_PAIR:
            evals[env].append(_spawn("eval", args, env=env, **{"eval-repeats": args.eval_repeats}))
            print(f"  repeat {rep} {env} evaluation: {evals[env][-1]['eval_s']:.2f} s", flush=True)
    table = ["", "## Gymnasium's MuJoCo beside Brax's (ours)", "", stamp, "",
             "| env | algo | env-steps/s | gym / Brax | compile s | runs (env-steps/s) |",
             "|---|---|---|---|---|---|"]
    for env, algo in kinds:
        rs = runs[env, algo]
        ratio = _median(rs, "sps") / _median(runs[GYM_PAIR[0], algo], "sps")
        each = ", ".join(f"{r['sps']:.0f}" for r in rs)
        table.append(f"| {env} | {algo} | {_median(rs, 'sps'):.1f} | {ratio:.2f}x | "
                     f"{_median(rs, 'compile_s'):.1f} | {each} |")
    table += ["", "| env | evaluation s (10 episodes, untrained policy) | ms per evaluation step "
              "| gym / Brax per step | steps per evaluation |", "|---|---|---|---|---|"]
    brax_ms = statistics.median(r["ms_per_step"] for r in evals[GYM_PAIR[0]])
    for env in GYM_PAIR:
        ms = statistics.median(r["ms_per_step"] for r in evals[env])
        steps = sorted({n for r in evals[env] for n in r["steps"]})
        table.append(f"| {env} | {_median(evals[env], 'eval_s'):.2f} | {ms:.2f} | "
                     f"{ms / brax_ms:.2f}x | {', '.join(map(str, steps))} |")
    print("\n".join(table), flush=True)
    return table


HEADER = """# Benchmark: Brax SAC vs catsac_jax (`make bench`)

Written by `experiments/benchmarks/bench.py` only: each run rewrites the sections it measures on its CPU
kind (named in the heading) and keeps the others, other kinds' included; every section names
the command, commit, date and CPU that made it (headings without a kind predate them). Setting
of all sections but Time to a result (which gives its own): env=ant backend=mjx (the Gymnasium
section also gym/Ant-v5), 1 env, 1 update per env step, batch 256, 2x256 MLPs, learning_starts
5000, 3 timed 1000-step epochs per run, medians of alternating repeats; 2-core x86_64 CPU, no
GPU. Hand analysis of these figures: `bench-notes.md`.
"""
SECTION_ORDER = ("Trainers side by side", "Time to a result", "Seeds: one program or one process each",
                 "FLOP bound", "Vmapped seeds (ours)",
                 "Vectorised envs (ours, 1 seed, eval_every 1024)",
                 "Gymnasium's MuJoCo beside Brax's (ours)",
                 "The env alone: Gymnasium's MuJoCo beside Brax's")


def _sections(text: str) -> dict[str, str]:
    """`## ` sections of a markdown text by heading (each with its heading line)."""
    out = {}
    for part in text.split("\n## ")[1:]:
        heading = part.split("\n", 1)[0].strip()
        out[heading] = "## " + part.strip() + "\n"
    return out


def on_cpu(text: str, kind: str) -> str:
    """`text` with every section heading naming the CPU kind it was measured on, so that a
    run on one kind replaces that kind's figures and keeps the other kinds' beside them."""
    return "\n".join(f"{line}: {kind}" if line.startswith("## ") else line
                     for line in text.split("\n"))


def _order(heading: str) -> tuple[int, str]:
    """A section's place: by SECTION_ORDER's title (a kind's sections after the title's
    unmarked one), then by CPU kind."""
    rank = next((i for i, title in enumerate(SECTION_ORDER)
                 if heading == title or heading.startswith(title + ": ")), len(SECTION_ORDER))
    return rank, heading


def write_sections(path: str, new: str) -> None:
    """The file with `new`'s sections replaced or added and the others kept, in a fixed order."""
    old = open(path).read() if os.path.exists(path) else ""
    sections = {**_sections(old), **_sections("\n" + new)}
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        fh.write(HEADER + "\n" + "\n".join(sections[h] for h in sorted(sections, key=_order)))
    os.replace(path + ".tmp", path)


if __name__ == "__main__":
    main()
