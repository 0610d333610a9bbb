"""experiments/benchmarks/bench.py rewrites only the sections it measured in bench.md, keeping the rest."""

import os

from experiments.benchmarks import bench
from tests.helpers import REPO


def test_a_run_of_some_sections_keeps_the_others(tmp_path):
    path = str(tmp_path / "bench.md")
    bench.write_sections(path, "\n## FLOP bound\n\nold flops\n\n## Vmapped seeds (ours)\n\nseeds\n")
    bench.write_sections(path, "\n## Trainers side by side\n\ntrainers\n\n## FLOP bound\n\nnew flops\n")
    text = open(path).read()
    assert text.startswith(bench.HEADER)
    assert text.index("## Trainers") < text.index("## FLOP bound") < text.index("## Vmapped seeds")
    assert "new flops" in text and "old flops" not in text and "seeds" in text
    bench.write_sections(path, "")  # nothing measured: the file stays as it was
    assert open(path).read() == text


def test_each_cpu_kind_keeps_its_own_sections(tmp_path):
    path = str(tmp_path / "bench.md")
    zen3, zen4 = "AMD EPYC (family 25 model 1, AVX2)", "AMD EPYC (family 25 model 17, AVX512-BF16)"
    bench.write_sections(path, bench.on_cpu("\n## FLOP bound\n\nzen4 flops\n", zen4))
    bench.write_sections(path, bench.on_cpu("\n## Trainers side by side\n\nzen3 trainers\n"
                                            "\n## FLOP bound\n\nzen3 flops\n", zen3))
    bench.write_sections(path, bench.on_cpu("\n## FLOP bound\n\nzen3 again\n", zen3))
    text = open(path).read()
    assert f"## FLOP bound: {zen3}\n\nzen3 again" in text and "zen3 flops" not in text
    assert f"## FLOP bound: {zen4}\n\nzen4 flops" in text
    assert text.index("## Trainers side by side: ") < text.index(f"## FLOP bound: {zen3}")


def test_the_committed_file_is_in_the_written_form(tmp_path):
    committed = os.path.join(REPO, "experiments", "results", "bench.md")
    copy = tmp_path / "bench.md"
    copy.write_text(open(committed).read())
    bench.write_sections(str(copy), "")
    assert copy.read_text() == open(committed).read()


def test_timings_name_the_cpu_kind_not_only_its_model(tmp_path):
    """Two machines both called "AMD EPYC" (a Zen 3 with AVX2 only, a Zen 4 with AVX512-BF16)
    must record different kinds; the widest unit wins; no cpuinfo falls back to the arch."""
    from experiments import machine

    def kind(flags, family="25", model="1"):
        path = tmp_path / f"cpuinfo-{model}"
        path.write_text(f"processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: {family}\n"
                        f"model\t\t: {model}\nmodel name\t: AMD EPYC\nflags\t\t: {flags}\n\n"
                        "processor\t: 1\nmodel name\t: other\n")
        return machine.cpu_kind(str(path))

    assert kind("fpu avx avx2") == "AMD EPYC (family 25 model 1, AVX2)"
    assert kind("avx2 avx512f avx512_bf16", model="17") == "AMD EPYC (family 25 model 17, AVX512-BF16)"
    assert kind("avx2 avx512f avx512_bf16 amx_bf16", family="6", model="143").endswith(
        "(family 6 model 143, AMX-BF16)")
    assert machine.cpu_model(str(tmp_path / "missing")) == machine.platform.machine()


def test_steal_is_read_from_proc_stat_and_bf16_counts_as_fast_only_with_amx(tmp_path):
    from experiments import machine

    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  100 0 50 800 10 0 0 40 5 0\ncpu0 50 0 25 400 5 0 0 20 0 0\n")
    assert machine.cpu_ticks(str(stat)) == (40, 1000)
    stat2 = tmp_path / "stat2"
    stat2.write_text("cpu  200 0 100 1600 20 0 0 80 5 0\n")
    assert machine.steal_share((40, 1000), machine.cpu_ticks(str(stat2))) == 40 / 1000
    assert machine.steal_share((40, 1000), (40, 1000)) == 0.0
    assert machine.cpu_ticks(str(tmp_path / "missing")) == (0, 0)

    def cpuinfo(flags):
        path = tmp_path / "cpuinfo"
        path.write_text(f"processor\t: 0\nmodel name\t: X\nflags\t\t: {flags}\n")
        return str(path)

    assert machine.has_amx(cpuinfo("avx2 avx512f avx512_bf16 amx_bf16"))
    assert not machine.has_amx(cpuinfo("avx2 avx512f avx512_bf16"))
    assert not machine.has_amx(str(tmp_path / "missing"))


def test_the_time_section_runs_what_a_user_types():
    """Its training command is a valid run of the stated setting (half random, half learning,
    one evaluation episode, the paper's sizes), and the other tools are pointed at that run."""
    from catsac_jax.config import Config, resolve
    from catsac_jax.host import cli

    commands = bench.time_commands("/tmp/r", "catsac", steps=2000)
    assert commands["train"][1:3] == ["-m", "catsac_jax.train"]
    cfg, given = cli.parse_args(commands["train"][3:])
    cfg = resolve(cfg)
    assert (cfg.env, cfg.algo, cfg.total_steps, cfg.learning_starts, cfg.eval_every,
            cfg.eval_episodes, cfg.run_dir) == ("ant", "catsac", 2000, 1000, 1000, 1, "/tmp/r")
    defaults = Config()
    assert (cfg.batch_size, cfg.hidden_size, cfg.buffer_size) == (
        defaults.batch_size, defaults.hidden_size, defaults.buffer_size)
    assert commands["resume"][3:] == ["resume=/tmp/r", "total_steps=3000"]
    assert commands["evaluate"][2:4] == ["catsac_jax.evaluate", "/tmp/r"]
    assert commands["render"][2:4] == ["catsac_jax.render", "/tmp/r"]
    assert bench.brax_time_command(2000)[-4:] == ["--learning-starts", "1000", "--learning-chunks", "1"]


def test_processes_beyond_the_cores_run_in_waves_and_sum_per_wave(monkeypatch):
    """5 one-seed processes on 2 cores: waves of 2, 2 and 1; the aggregate is a full wave's
    summed rate (averaged over full waves), not the lone last process's."""
    started = []

    def fake(kind, args, count, **extra):
        started.append(count)
        return [{"sps": 100.0 + 10 * len(started)} for _ in range(count)]

    monkeypatch.setattr(bench, "_spawn_at_once", fake)
    out = bench.sweep_processes("sac", None, seeds=5, cores=2)
    assert started == [2, 2, 1]
    assert out["aggregate"] == (2 * 110 + 2 * 120) / 2
    assert bench.sweep_processes("sac", None, seeds=1, cores=2)["aggregate"] == 140.0


def test_the_new_sections_take_their_place_in_the_file(tmp_path):
    path = str(tmp_path / "bench.md")
    bench.write_sections(path, "\n## FLOP bound\n\nf\n\n## Seeds: one program or one process each\n\ns\n")
    bench.write_sections(path, "\n## Time to a result\n\nt\n\n## Trainers side by side\n\nx\n")
    text = open(path).read()
    assert (text.index("## Trainers") < text.index("## Time to a result")
            < text.index("## Seeds: one program") < text.index("## FLOP bound"))


def test_the_time_and_sweeps_tables_from_known_timings(monkeypatch):
    """Each row's median and its ratio to Brax's row, from fake process timings: Brax's
    training 40 s, ours 20 s (0.50x); the tools have no Brax counterpart."""
    import argparse

    def process(cmd, cache):
        brax = "--worker" in cmd
        tool = next((t for t in ("resume", "evaluate", "render") if any(t in c for c in cmd[2:4])), "")
        return {"wall_s": 40.0 if brax else {"evaluate": 5.0, "render": 3.0}.get(
            tool, 12.0 if cmd[3].startswith("resume=") else 20.0), "steal": 0.0}

    monkeypatch.setattr(bench, "_process", process)
    stamp = "_Section made by ..., 2 CPUs; learning_starts 5000, 3 timed 1000-step epochs per run._"
    table = "\n".join(bench._time_section(argparse.Namespace(repeats=2, time_steps=2000), stamp))
    assert "\n_Section made by ..., 2 CPUs._\n" in table and "learning_starts 5000" not in table
    assert "| train, cold cache | Brax's SAC | 40.0 | 1.00x | 40.0, 40.0 | 0.0% |" in table
    assert "| train, warm cache | our CAT-SAC | 20.0 | 0.50x |" in table
    assert "| resume | our SAC | 12.0 |  |" in table and "| render | our SAC | 3.0 |  |" in table

    # the one program (seeds=2): 60 env-steps/s per seed; one-seed processes: ours 50, Brax's 45
    monkeypatch.setattr(bench, "_spawn_at_once", lambda kind, args, count, **extra: [
        {"sps": 60.0 if "seeds" in extra else 50.0 if kind == "sac" else 45.0, "devices": 2}
        for _ in range(count)])
    args = argparse.Namespace(repeats=1, sweep_seeds=[2], learning_starts=5000, learning_chunks=3)
    table = "\n".join(bench._sweeps_section(args, "stamp"))
    cores = os.cpu_count()
    assert "| 2 | our SAC, seeds=N in one program | 120.0 | " in table
    assert f"| 2 | Brax's SAC, N one-seed processes | {45.0 * min(2, cores):.1f} |" in table
