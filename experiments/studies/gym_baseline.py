"""Our SAC beside Stable-Baselines3-JAX's (SBX) on Gymnasium's Hopper-v5: the check that our
SAC is a faithful SAC on the paper's own benchmark before any long run on it.

Both: Table 2's settings as far as SBX's arguments go (lr 3e-4, batch 256, 2x256 ReLU MLPs,
two critics, buffer 1e6, gamma 0.99, tau 0.005, 5000 steps of uniform random actions, one
update per env step, automatic temperature from 1.0 with target entropy -|A|), 3 seeds x 100K
env steps, 10 deterministic evaluation episodes every 1000 steps on a separate env. SBX pulls
stable-baselines3 and PyTorch, so it lives in its own virtual environment
(`experiments/.venv-sbx`, git-ignored, made by `setup`), never in the project's.

    python experiments/studies/gym_baseline.py            # setup, ours, sbx, report (resumable)
    python experiments/studies/gym_baseline.py report     # redraw from the kept results

Ours trains its 3 seeds as one program in runs/gym_baseline/sac (Ctrl-C checkpoints; the same
command resumes); SBX trains one seed at a time, each written to
experiments/results/gym/sbx/seed<k>.csv when it finishes (an interrupted seed starts over).
The whole-run wall times are taken one trainer at a time on the same machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from experiments import machine, revision

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OUT = os.path.join(REPO, "experiments", "results", "gym")
VENV = os.path.join(REPO, "experiments", ".venv-sbx")
WORK = os.path.join(REPO, "runs", "gym_baseline")  # our runs' directories while they train
GYM_ID = "Hopper-v5"
SEEDS = (0, 1, 2)
ALONE = f"sac-seed{SEEDS[-1]}-alone"  # our speed check's run: SBX's last seed, alone
STEPS = 100_000
EVAL_EVERY, EVAL_EPISODES, LEARNING_STARTS = 1000, 10, 5000
# SBX and what it pulls, pinned; the rest (jax, gymnasium, mujoco, ...) from our own lock, so
# that both trainers step the same Gymnasium and MuJoCo. PyTorch's CPU build: SB3 imports it.
SBX_PACKAGES = ["sbx-rl==0.28.0", "stable-baselines3==2.9.2", "torch==2.13.0+cpu",
                "tfp-nightly", "gymnasium[mujoco]"]
KEPT = ("config.yaml", "metrics.csv", "summary.json", "segments.json")


def setup() -> None:
    python = os.path.join(VENV, "bin", "python")
    if os.path.exists(os.path.join(VENV, ".installed")):
        return
    if not os.path.exists(python):
        subprocess.run([sys.executable, "-m", "venv", VENV], check=True)
    subprocess.run([python, "-m", "pip", "install", "-q", "-c", os.path.join(REPO, "requirements.lock"),
                    *SBX_PACKAGES], check=True)
    open(os.path.join(VENV, ".installed"), "w").close()


# ---------------------------------------------------------------- ours

def _train_ours(seeds: tuple[int, ...], name: str) -> None:
    """Our SAC on `seeds` in one program (a buffer as long as the run never wraps: it equals
    the 1e6 one and keeps the checkpoints small), kept in results/gym/runs/<name>/."""
    keep, work = os.path.join(OUT, "runs", name), os.path.join(WORK, name)
    if os.path.exists(os.path.join(keep, "summary.json")):
        return
    args = [f"env=gym/{GYM_ID}", "algo=sac", f"seeds={len(seeds)}", f"seed={seeds[0]}",
            f"total_steps={STEPS}", f"buffer_size={STEPS}", f"eval_every={EVAL_EVERY}",
            f"eval_episodes={EVAL_EPISODES}", f"learning_starts={LEARNING_STARTS}"]
    if os.path.exists(os.path.join(work, "config.yaml")):
        args = [f"resume={work}"]
    else:
        os.makedirs(WORK, exist_ok=True)
        args.append(f"run_dir={work}")
    segments_path = work + ".segments.json"
    segments = json.load(open(segments_path)) if os.path.exists(segments_path) else []
    start, commit = time.time(), revision.stamp()  # the code it trains with: the commit it starts at
    code = subprocess.run([sys.executable, "-m", "catsac_jax.train", *args], cwd=REPO).returncode
    # Each start or resume, until it stopped (a stop checkpoints first: nothing is redone);
    # not a start stopped before it wrote anything.
    if os.path.exists(os.path.join(work, "config.yaml")):
        segments.append({"commit": commit, "cpu": machine.cpu_kind(),
                         "wall_s": time.time() - start, "exit": code})
        with open(segments_path, "w") as fh:
            json.dump(segments, fh, indent=1)
    if code != 0:
        sys.exit(code)
    os.makedirs(keep, exist_ok=True)
    shutil.copy(segments_path, os.path.join(keep, "segments.json"))
    for name in KEPT[:-1]:
        shutil.copy(os.path.join(work, name), keep)


def ours() -> None:
    """The learning check: our 3 seeds in one program."""
    _train_ours(SEEDS, "sac")


def alone() -> None:
    """The speed check: our SAC on SBX's last seed alone, one seed per program as SBX trains,
    on the machine SBX's last seed ran on (the 3-seed program shares each step's work over its
    seeds, so its whole-run time is not one seed's)."""
    with open(os.path.join(OUT, "sbx", f"seed{SEEDS[-1]}.json")) as fh:
        sbx_cpu = json.load(fh)["cpu"]
    if sbx_cpu != machine.cpu_kind() and not os.path.exists(os.path.join(OUT, "runs", ALONE)):
        sys.exit(f"SBX's seed {SEEDS[-1]} ran on {sbx_cpu}, this is {machine.cpu_kind()}: "
                 "the speed check needs both on one kind (remove its sbx/ files to rerun it here)")
    _train_ours((SEEDS[-1],), ALONE)


# ---------------------------------------------------------------- SBX (runs in its own venv)

def sbx_worker(seed: int, path: str) -> None:
    """One SBX SAC seed; its evaluations into `path` (written whole at the end)."""
    import gymnasium
    import numpy as np
    from sbx import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = gymnasium.make(GYM_ID)
    eval_env = Monitor(gymnasium.make(GYM_ID))
    eval_env.reset(seed=10_000 + seed)
    rows, start, commit = [], time.time(), revision.stamp()
    if os.path.exists(path + ".partial"):  # an interrupted attempt: this one starts over
        os.remove(path + ".partial")
    eval_seconds = [0.0]

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % EVAL_EVERY == 0:
                began = time.time()
                returns, _ = evaluate_policy(self.model, eval_env, n_eval_episodes=EVAL_EPISODES,
                                             deterministic=True, return_episode_rewards=True)
                eval_seconds[0] += time.time() - began
                rows.append({"step": self.num_timesteps, "eval_return": float(np.mean(returns)),
                             "eval_return_std": float(np.std(returns)),
                             "wall_s": time.time() - start})
                with open(path + ".partial", "a") as fh:  # progress, for whoever watches
                    fh.write(json.dumps(rows[-1]) + "\n")
            return True

    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000,
                learning_starts=LEARNING_STARTS, batch_size=256, tau=0.005, gamma=0.99,
                train_freq=1, gradient_steps=1, ent_coef="auto", target_entropy="auto",
                policy_kwargs=dict(net_arch=[256, 256], n_critics=2), seed=seed, verbose=0)
    model.learn(total_timesteps=STEPS, callback=Evaluate())
    wall = time.time() - start
    with open(path + ".tmp", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    os.replace(path + ".tmp", path)
    os.remove(path + ".partial")
    with open(path.replace(".csv", ".json"), "w") as fh:
        json.dump({"seed": seed, "wall_s": wall, "eval_s": eval_seconds[0], "steps": STEPS,
                   "commit": commit, "cpu": machine.cpu_kind()}, fh)


def sbx() -> None:
    os.makedirs(os.path.join(OUT, "sbx"), exist_ok=True)
    python = os.path.join(VENV, "bin", "python")
    for seed in SEEDS:
        path = os.path.join(OUT, "sbx", f"seed{seed}.csv")
        if os.path.exists(path):
            continue
        print(f"SBX SAC seed {seed} ...", flush=True)
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        code = subprocess.run([python, os.path.abspath(__file__), "sbx-worker", str(seed), path],
                              env=env).returncode
        if code != 0:
            sys.exit(code)


# ---------------------------------------------------------------- report

def _read(path: str) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from experiments.reports.mujoco_report import STD_NOTE, p_text, welch_p

    def segments_of(name):
        with open(os.path.join(OUT, "runs", name, "segments.json")) as fh:
            return json.load(fh)

    curves = {"ours (catsac_jax SAC)": {}, "SBX SAC": {}}
    for r in _read(os.path.join(OUT, "runs", "sac", "metrics.csv")):
        curves["ours (catsac_jax SAC)"].setdefault(int(r["seed"]), []).append(
            (int(r["step"]), float(r["eval_return"])))
    sbx_info = {}
    for seed in SEEDS:
        curves["SBX SAC"][seed] = [(int(r["step"]), float(r["eval_return"]))
                                   for r in _read(os.path.join(OUT, "sbx", f"seed{seed}.csv"))]
        with open(os.path.join(OUT, "sbx", f"seed{seed}.json")) as fh:
            sbx_info[seed] = json.load(fh)

    fig, ax = plt.subplots(figsize=(7, 4))
    table = []
    for (name, per_seed), color in zip(curves.items(), ("tab:blue", "tab:orange"), strict=True):
        steps = np.asarray([s for s, _ in per_seed[SEEDS[0]]])
        values = np.asarray([[v for _, v in per_seed[seed]] for seed in SEEDS])
        mean, std = values.mean(0), values.std(0)
        ax.plot(steps, mean, color=color, label=name)
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
        last10 = values[:, -10:].mean(1)  # each seed's mean over its last 10 evaluations
        table.append((name, values[:, -1], last10, values.max(1)))
    ax.set(xlabel="env steps", ylabel="eval return (10 episodes)",
           title=f"SAC on Gymnasium {GYM_ID}: {len(SEEDS)} seeds, mean +- std")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "sbx_baseline.png"), dpi=120)

    lines = [f"| trainer | eval @{STEPS // 1000}K, per seed | mean +- std | mean of last 10 "
             "evals, per seed | mean +- std | best eval, mean |", "|---|---|---|---|---|---|"]
    for name, final, last10, best in table:
        cells = [f"{', '.join(f'{v:.0f}' for v in x)} | {x.mean():.0f} +- {x.std():.0f}"
                 for x in (final, last10)]
        lines.append(f"| {name} | {' | '.join(cells)} | {best.mean():.0f} |")
    (_, ours_final, ours_last10, _), (_, sbx_final, sbx_last10, _) = table
    lines += ["", f"Ours minus SBX: eval @{STEPS // 1000}K {ours_final.mean() - sbx_final.mean():+.0f} "
              f"(Welch p {p_text(welch_p(ours_final, sbx_final))}), mean of the last 10 evals "
              f"{ours_last10.mean() - sbx_last10.mean():+.0f} "
              f"(Welch p {p_text(welch_p(ours_last10, sbx_last10))}). {STD_NOTE}", ""]

    # Whole-run wall times (evaluations included, and ours its compilation, once per start or
    # resume), each with the CPU it ran on: they compare only within one kind.
    lines += [f"| run ({STEPS // 1000}K env steps per seed) | CPU | whole-run wall s "
              "| env-steps/s, all its seeds |", "|---|---|---|---|"]
    speed_rows = [(f"ours, seeds {SEEDS[0]}-{SEEDS[-1]} in one program", segments_of("sac"),
                   len(SEEDS))]
    speed_rows += [(f"SBX, seed {seed} (of which evaluation {info['eval_s']:.0f} s)", [info], 1)
                   for seed, info in sbx_info.items()]
    alone_path = os.path.join(OUT, "runs", ALONE)
    if os.path.exists(alone_path):
        speed_rows.append((f"ours, seed {SEEDS[-1]} alone", segments_of(ALONE), 1))
    commits = {seg["commit"] for _, segs, _ in speed_rows for seg in segs}
    for name, segs, seeds in speed_rows:
        wall = sum(seg["wall_s"] for seg in segs)
        cpus = ", ".join(dict.fromkeys(seg["cpu"] for seg in segs))
        lines.append(f"| {name} | {cpus} | {wall:.0f} | {seeds * STEPS / wall:.1f} |")
    if os.path.exists(alone_path):
        ours_alone = segments_of(ALONE)
        sbx_last = sbx_info[SEEDS[-1]]
        ratio = sbx_last["wall_s"] / sum(seg["wall_s"] for seg in ours_alone)
        lines += ["", f"Side by side on one machine ({sbx_last['cpu']}), one seed each, one "
                  f"after the other: ours trains {ratio:.2f}x as fast as SBX."]
    text = (f"_Made by `python experiments/studies/gym_baseline.py`; trained at commit(s) "
            f"{', '.join(sorted(commits))}, {os.cpu_count()} CPUs; ours trained its 3 seeds in "
            "one program, SBX one seed after another._\n\n" + "\n".join(lines) + "\n")
    with open(os.path.join(OUT, "sbx_baseline.md"), "w") as fh:
        fh.write(text)
    print(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", nargs="?", default="all",
                        choices=["all", "setup", "ours", "sbx", "alone", "report", "sbx-worker"])
    parser.add_argument("rest", nargs="*")
    args = parser.parse_args()
    if args.what == "sbx-worker":
        sbx_worker(int(args.rest[0]), args.rest[1])
        return
    steps = ["setup", "ours", "sbx", "alone", "report"] if args.what == "all" else [args.what]
    for step in steps:
        globals()[step]()


if __name__ == "__main__":
    main()
