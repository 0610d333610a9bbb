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
