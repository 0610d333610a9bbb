"""experiments/bench.py rewrites only the sections it measured in bench.md, keeping the rest."""

import os

import bench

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


def test_the_committed_file_is_in_the_written_form(tmp_path):
    committed = os.path.join(REPO, "experiments", "results", "bench.md")
    copy = tmp_path / "bench.md"
    copy.write_text(open(committed).read())
    bench.write_sections(str(copy), "")
    assert copy.read_text() == open(committed).read()
