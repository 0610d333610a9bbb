"""The project's experiments: campaigns/ (the engine and its run lists), reports/ (tables and
figures from committed CSVs), benchmarks/ (speed and memory), studies/ (one-off studies and
their analyses), machine.py (the CPU kind every timing records). Each script runs as a file
(`python experiments/<folder>/<script>.py`) or as a module (`python -m experiments.<folder>.<script>`)
from the repository root; experiments/README.md lists them."""
