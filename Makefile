# Every target creates .venv and installs the pinned set on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
VIEWER := $(VENV)/share/catsac_jax/viewer/.fetched
# Headless Chromium (the viewer's browser test) and EGL for MuJoCo's offscreen renderer (GIFs).
SYSTEM_DEPS := chromium libegl1 libgl1-mesa-dri
ARGS ?=

.PHONY: install install-gpu system-deps test test-fast train lint docs bench bench-update bench-chunks bench-gpu sim-to-sim sim-to-sim-report sim-to-sim-runs sim-to-sim-plan bench-memory swiss-roll curves gym-baseline mujoco mujoco-plan mujoco-report ablations ablations-plan ablations-report gym gym-plan gym-report mechanism mechanism-plan mechanism-report precision precision-plan precision-report pooled-report report campaigns clean

$(STAMP): pyproject.toml requirements.lock
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c requirements.lock -e ".[dev,dmc,gym,onnx,report,wandb,docs]"
	touch $(STAMP)

# The viewer's JS libraries (three.js, lil-gui, pako, es-module-shims), pinned and digest-checked,
# from the npm registry: the HTML viewer inlines them, so nothing is fetched when it is made.
$(VIEWER): $(STAMP) catsac_jax/tools/viewer.py
	$(PY) -m catsac_jax.tools.viewer fetch
	mkdir -p $(dir $(VIEWER)) && touch $(VIEWER)

install: $(STAMP) $(VIEWER)

# On a machine with an NVIDIA GPU: the CUDA plugin of the pinned jaxlib, then the devices jax sees.
CUDA ?= cuda12
install-gpu: install
	$(PY) -m pip install -q -c requirements.lock -e ".[$(CUDA)]"
	$(PY) -m catsac_jax.devices

# Debian packages, installed only when missing (with sudo unless root).
system-deps:
	@if ! command -v chromium >/dev/null || ! ldconfig -p | grep -q 'libEGL.so.1 '; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $(SYSTEM_DEPS) >/dev/null; \
	fi

# Two workers (pytest-xdist), each module whole on one: the suite keeps about one core busy
# when run in one process. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2
test: $(STAMP) $(VIEWER) system-deps
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15

# The unit tests only: nothing that trains or launches a process (those are marked `slow`).
test-fast: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

train: $(STAMP)
	$(PY) -m catsac_jax.train env=ant $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check catsac_jax tests experiments

# docs/config.md from the typed Config (a test fails when it is stale), then the MkDocs site
# into site/ (offline; open site/index.html).
docs: $(STAMP)
	$(PY) -m catsac_jax.host.cli docs/config.md
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

# Brax's SAC beside ours: the trainers (both precisions, and what precision=auto picks), time to a
# result, seeds as one program or processes (~1 h on a 2-core AMD EPYC); ARGS="--sections all": every section.
bench: $(STAMP)
	$(PY) experiments/benchmarks/bench.py $(ARGS)

bench-update: $(STAMP)
	$(PY) experiments/benchmarks/bench_update.py $(ARGS)

# Real training chunks of several configs, interleaved in one process (robust to drift); by
# default SAC, CAT-SAC and SAC in bfloat16, or: make bench-chunks ARGS='--variants "algo=sac" "algo=sac precision=bfloat16"'
bench-chunks: $(STAMP)
	$(PY) experiments/benchmarks/bench_chunks.py $(ARGS)

# On a GPU (< 8 min): ant at the paper's protocol for 1, 8, 128 seeds and 1024 envs beside Brax's
# SAC, f32 and bf16, into experiments/results/gpu.md; ARGS="--smoke" checks it anywhere (tiny sizes).
bench-gpu: $(STAMP)
	$(PY) experiments/benchmarks/bench_gpu.py $(ARGS)

bench-memory: $(STAMP)
	$(PY) experiments/benchmarks/memory.py --algo sac --out experiments/results/memory.md $(ARGS)

swiss-roll: $(STAMP)
	$(PY) experiments/studies/swiss_roll.py $(ARGS)

# The README's example curves, SAC and CAT-SAC: inverted_pendulum into experiments/results/curves/;
# ARGS="--preset dmc-cheetah": dmc/CheetahRun into experiments/results/dmc_curves/ (resumable).
curves: $(STAMP)
	$(PY) experiments/studies/curves.py $(ARGS)

# Our SAC beside SBX's on Gymnasium's Hopper-v5, 3 seeds x 100K (resumable; ~2 h of CPU here):
# SBX in its own venv, experiments/.venv-sbx; results in experiments/results/gym/.
gym-baseline: $(STAMP)
	$(PY) experiments/studies/gym_baseline.py $(ARGS)

# Table 1 / Fig. 1 (issue 12): resumable, hours of CPU; Ctrl-C stops it with a checkpoint.
mujoco: $(STAMP)
	$(PY) experiments/campaigns/mujoco_campaign.py $(ARGS)

mujoco-plan: $(STAMP)
	$(PY) experiments/campaigns/mujoco_campaign.py --plan $(ARGS)

# Figures and tables from the results' CSVs alone (no training).
mujoco-report: $(STAMP)
	$(PY) experiments/reports/mujoco_report.py $(ARGS)

# Ablations and sparse rewards (issue 17): resumable, days of CPU; after the Table 1 campaign.
ablations: $(STAMP)
	$(PY) experiments/campaigns/ablations_campaign.py $(ARGS)

ablations-plan: $(STAMP)
	$(PY) experiments/campaigns/ablations_campaign.py --plan $(ARGS)

ablations-report: $(STAMP)
	$(PY) experiments/reports/ablations_report.py $(ARGS)

# Table 1 on Gymnasium's MuJoCo tasks: resumable, 11 h here (2 cores, two CPU kinds).
gym: $(STAMP)
	$(PY) experiments/campaigns/gym_campaign.py $(ARGS)

gym-plan: $(STAMP)
	$(PY) experiments/campaigns/gym_campaign.py --plan $(ARGS)

gym-report: $(STAMP)
	$(PY) experiments/reports/gym_report.py $(ARGS)

# The mechanism study on Gymnasium's tasks: CAT-SAC's curiosity in the states before a fall
# (danger tables at 50K, 100K, 200K) and the arms that follow from it (rev, level_scale 2 and
# 4, standardised curiosity inputs, SAC with a diagnostic model): resumable, ~34 h here.
mechanism: $(STAMP)
	$(PY) experiments/campaigns/mechanism_campaign.py $(ARGS)

mechanism-plan: $(STAMP)
	$(PY) experiments/campaigns/mechanism_campaign.py --plan $(ARGS)

mechanism-report: $(STAMP)
	$(PY) experiments/reports/mechanism_report.py $(ARGS)

# Does bfloat16 learn as well as float32? SAC and CAT-SAC in bf16 on Brax's hopper and
# halfcheetah, seeds 0-3, 200K, beside the Table 1 cells: resumable, ~12-20 h here; its verdict
# decides what precision=auto may pick.
precision: $(STAMP)
	$(PY) experiments/campaigns/precision_campaign.py $(ARGS)

precision-plan: $(STAMP)
	$(PY) experiments/campaigns/precision_campaign.py --plan $(ARGS)

precision-report: $(STAMP)
	$(PY) experiments/reports/precision_report.py $(ARGS)

# One verdict over both suites (rliable's interval estimates), from the committed results.
pooled-report: $(STAMP)
	$(PY) experiments/reports/pooled_report.py $(ARGS)

# Every table and figure of experiments/results/ again from the committed files, no training.
report: $(STAMP)
	$(PY) experiments/reports/mujoco_report.py && $(PY) experiments/reports/ablations_report.py && \
	$(PY) experiments/reports/gym_report.py && $(PY) experiments/reports/pooled_report.py && \
	$(PY) experiments/studies/sim_to_sim.py --report && $(PY) experiments/reports/mechanism_report.py && \
	$(PY) experiments/reports/precision_report.py && \
	$(PY) experiments/studies/gym_baseline.py report && $(PY) experiments/studies/curves.py --plot-only && \
	$(PY) experiments/studies/curves.py --preset dmc-cheetah --plot-only && \
	$(PY) experiments/studies/swiss_roll.py --plot-only

# The Table 1 campaigns' published policies in the other suite's simulator (evaluates what is
# new, ~1-2 min per policy pair here), into experiments/results/sim_to_sim/.
sim-to-sim: $(STAMP)
	$(PY) experiments/studies/sim_to_sim.py $(ARGS)

sim-to-sim-report: $(STAMP)
	$(PY) experiments/studies/sim_to_sim.py --report

# The Table 1 programs that finished before policies were published (Brax's hopper, walker2d,
# halfcheetah; Gymnasium's Hopper-v5) trained again for them (17-21 h here, the hoppers first):
# resumable like `make gym`.
sim-to-sim-runs: $(STAMP)
	$(PY) experiments/campaigns/sim_to_sim_campaign.py $(ARGS)

sim-to-sim-plan: $(STAMP)
	$(PY) experiments/campaigns/sim_to_sim_campaign.py --plan $(ARGS)

# The campaigns, one after the other (one heavy run at a time), committing each result.
campaigns: $(STAMP)
	$(PY) experiments/campaigns/mujoco_campaign.py --commit && $(PY) experiments/campaigns/ablations_campaign.py --commit \
	&& $(PY) experiments/campaigns/gym_campaign.py --commit && $(PY) experiments/campaigns/sim_to_sim_campaign.py --commit \
	&& $(PY) experiments/campaigns/mechanism_campaign.py --commit && $(PY) experiments/campaigns/precision_campaign.py --commit

clean:
	rm -rf $(VENV) .pytest_cache
