"""experiments/benchmarks/bench_gpu.py, the GPU benchmark no GPU has run yet: its smoke check (tiny sizes,
this CPU) runs every kind of setting through to the table, and the budget and the missing GPU
are handled."""

import re
import subprocess
import sys

import jax
import pytest

from experiments.benchmarks import bench_gpu
from tests.helpers import REPO, cli_env, main_in_process


@pytest.mark.slow
def test_the_smoke_check_measures_every_kind_of_setting(tmp_path):
    out = tmp_path / "gpu.md"
    proc = subprocess.run([sys.executable, "experiments/benchmarks/bench_gpu.py", "--smoke",
                           "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO, env=cli_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith(f"wrote {out}")
    text = out.read_text()
    assert text.startswith("# GPU benchmark (smoke check")
    assert f"Device: {jax.default_backend()}" in text  # this machine's, whatever it has
    rows = [line.split("|")[1:-1] for line in text.splitlines() if line.startswith("| paper")
            or line.startswith("| parallel")]
    wanted = bench_gpu.settings(bench_gpu.SMOKE, smoke=True)
    assert [(r[1].strip(), r[2].strip(), r[3].strip()) for r in rows] == [
        (s.trainer, s.algo, s.precision) for s in wanted]
    for row in rows:
        per_seed, all_seeds, compile_s = (float(row[i]) for i in (8, 9, 10))
        seeds = int(row[4])
        assert per_seed > 0 and compile_s >= 0 and abs(all_seeds - per_seed * seeds) <= seeds
        assert re.fullmatch(r" \d+ \(host RSS\) ", row[11])
    assert re.search(r"our catsac \d+\.\d\dx Brax's SAC", text)


def test_the_rate_is_the_median_of_the_learning_chunks_alone():
    """Chunks of 100 env steps, learning from step 200: the chunks ending at 100 and 200 are
    random-phase chunks (fast: no updates) and are left out, as is the other seed."""
    rates = {100: 9000.0, 200: 8000.0, 300: 310.0, 400: 290.0, 500: 300.0, 600: 100.0}
    rows = [{"step": step, "seed": seed, "env_steps_per_s": rate + seed}
            for step, rate in rates.items() for seed in (0, 1)]
    assert bench_gpu.steady_sps(rows, 0, 200, 100) == 295.0  # median of 310, 290, 300, 100
    assert bench_gpu.steady_sps(rows, 1, 200, 100) == 296.0


def test_settings_come_most_wanted_first_and_the_budget_lists_what_it_left_out(tmp_path):
    real = bench_gpu.settings(bench_gpu.REAL, smoke=False)
    first = [(s.trainer, s.algo, s.seeds, s.num_envs, s.precision) for s in real[:9]]
    assert first == [("ours", a, n, 1, "float32") for n in (1, 8, 128) for a in ("sac", "catsac")] + [
        ("ours", "sac", 1, 1024, "float32"), ("ours", "catsac", 1, 1024, "float32"),
        ("brax", "sac", 1, 1024, "float32")]
    assert {s.precision for s in real[9:]} == {"bfloat16"} and len(set(real)) == len(real) == 17
    assert all(s.batch_size == 4096 and s.updates_per_step == 8 for s in real if s.num_envs > 1)
    out = tmp_path / "gpu.md"
    code, stdout, _ = main_in_process(bench_gpu.main, ["--smoke", "--budget-s", "0", "--out", str(out)])
    assert code == 0  # nothing failed: the budget left everything out, and the table says so
    assert out.read_text().count("not run: time budget") == len(bench_gpu.settings(bench_gpu.SMOKE, True))


def test_without_a_gpu_the_real_benchmark_is_refused_in_one_line(monkeypatch):
    """The device a CPU-only machine describes (this machine's own description, whatever it
    has, so that the test also runs on a GPU machine without running the benchmark)."""
    cpu_only = dict(bench_gpu.device_description(), platform="cpu", kind="cpu")
    monkeypatch.setattr(bench_gpu, "device_description", lambda: cpu_only)
    code, stdout, stderr = main_in_process(bench_gpu.main, [])
    assert code == 2 and stdout == ""
    assert stderr == "error: no GPU here (JAX sees only the CPU): run with --smoke to check the script\n"
