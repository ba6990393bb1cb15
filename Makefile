# Every target creates .venv on first use and installs into it, so a fresh machine needs only `make`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export RL_LOGGING_LEVEL ?= WARNING
# headless MuJoCo rendering (Mesa EGL); the rendering tests skip where GL is missing
export MUJOCO_GL ?= egl

.PHONY: install train test test-slow lint bench bench-env reproduce-pixelworld reproduce-tetherball reproduce-gym report readme-tables make-train-results clean

# One resolve, without pip's byte-compiling of every module of the venv: the byte-code of what a
# run imports, a fifth of them, is written by importing it once, beside the tests' own libraries
# on the other core (docs/usage.md, "Test time"). Where the environment sets
# PYTHONDONTWRITEBYTECODE, every interpreter would otherwise recompile torch at each start;
# `make test` unsets it too, so what a test imports besides compiles once.
TEST_IMPORTS := import scipy.optimize, scipy.stats, sklearn.decomposition, sklearn.feature_selection, \
	matplotlib.pyplot, matplotlib.backends.backend_pdf, pytest, xdist, imageio, \
	tensorboard.backend.event_processing.event_accumulator, movement_primitives.dmp
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --no-compile -c constraints.txt torch -e '.[tetherball,gym,report,dev,cluster]'
	PYTHONDONTWRITEBYTECODE= $(PY) -c 'import rwdr.train, rwdr.report' & run=$$!; \
	PYTHONDONTWRITEBYTECODE= $(PY) -c '$(TEST_IMPORTS)' || true; wait $$run
	touch $(STAMP)

install: $(STAMP)

# The main job on a budget that ends in a few minutes on 2 cores; override with ARGS="...".
TRAIN_ARGS ?= task=pixelworld reducer=rwpca algo=reps iterations=20 eval.every=5
train: $(STAMP)
	$(PY) -m rwdr.train $(TRAIN_ARGS) $(ARGS)

# one pytest-xdist worker per core; a file's tests stay on one worker (module fixtures run once)
test: $(STAMP)
	PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q -n auto --dist loadfile $(ARGS)

test-slow: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[stats]'  # rliable, the report's reference
	PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q -m slow $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check rwdr envs tests hydra_plugins experiments
	$(PY) -m ruff format --check rwdr envs tests hydra_plugins experiments

# The hot paths side by side in one process (a few minutes); writes docs/benchmarks.md.
# BENCH_ARGS="--quick" is the smoke run, "--items 1,3" a subset, "--repeats 7" more repeats,
# "--sweep-only" item 8's Fig. 4 sweep row alone (from docs/results/fig4_lockstep/timing.json).
bench: $(STAMP)
	$(PY) -m rwdr.bench $(BENCH_ARGS)

# Item 5 of `make bench` on its own (batched pixelworld vs Gymnasium's SyncVectorEnv).
bench-env: $(STAMP)
	$(PY) -m rwdr.envs.bench

# Fig. 4: six methods x SEEDS seeds. A job runs SEED_BLOCK seeds of one method in lockstep (trials=,
# one process: docs/method.md, "Trials in lockstep"); jobs run one per core, each in its own process
# (a job killed by the OS fails alone, its reason in its folder's error.txt); SEEDS must be a
# multiple of SEED_BLOCK. DDPG runs its own blocks of DDPG_BLOCK seeds (each trial holds a replay
# buffer of up to 0.9 GB). Rerunning runs only what is not finished: finished trials are skipped,
# interrupted or failed ones resume from their checkpoints. The report runs even when jobs failed
# (it lists them); the target then exits with the sweeps' status.
# Trials land in $(SWEEP_DIR)/<method>/seeds=<a>-<b>/seed=<k>/.
SWEEP_DIR ?= outputs/reproduce/pixelworld
SEEDS ?= 20
SEED_BLOCK ?= $(SEEDS)
DDPG_BLOCK ?= $(shell [ $(SEEDS) -lt 5 ] && echo $(SEEDS) || echo 5)
check_blocks = $(if $(filter-out 0,$(shell expr $(1) % $(2))),$(error $(1) seeds do not split into blocks of $(2)))
METHODS ?= none,pre_pca,cmi,pca,rwpca
REPRO_ARGS ?= iterations=50 eval.every=5
SWEEP_LAYOUT = skip_finished=true resume=true log.progress=false hydra.sweep.dir=$(SWEEP_DIR) \
	'hydra.sweep.subdir="$${rwdr_job_subdir:$${method},$${seed},$${trials}}"'
reproduce-pixelworld: $(STAMP)
	$(call check_blocks,$(SEEDS),$(SEED_BLOCK))$(call check_blocks,$(SEEDS),$(DDPG_BLOCK))
	$(PY) -m rwdr.train -m hydra/launcher=parallel 'seed=range(0,$(SEEDS),$(SEED_BLOCK))' \
		trials=$(SEED_BLOCK) +method=$(METHODS) $(REPRO_ARGS) $(SWEEP_LAYOUT); \
	status=$$?; \
	$(PY) -m rwdr.train -m hydra/launcher=parallel 'seed=range(0,$(SEEDS),$(DDPG_BLOCK))' \
		trials=$(DDPG_BLOCK) +method=ddpg $(REPRO_ARGS) $(SWEEP_LAYOUT) || status=$$?; \
	$(PY) -m rwdr.report $(SWEEP_DIR) --expected-seeds $(SEEDS) && exit $$status

# Fig. 5: five methods x TB_TRIALS trials on tetherball, in lockstep blocks, resumable and isolated
# like reproduce-pixelworld. Jobs run one per core, so each simulates on one thread (task.nthread=1).
TB_SWEEP_DIR ?= outputs/reproduce/tetherball
TB_TRIALS ?= 10
TB_BLOCK ?= $(TB_TRIALS)
TB_METHODS ?= none,pre_pca,cmi,pca,rwpca
TB_ARGS ?=
TB_TASK ?= tetherball
reproduce-tetherball: $(STAMP)
	$(call check_blocks,$(TB_TRIALS),$(TB_BLOCK))
	$(PY) -m rwdr.train -m hydra/launcher=parallel task=$(TB_TASK) task.nthread=1 \
		'seed=range(0,$(TB_TRIALS),$(TB_BLOCK))' trials=$(TB_BLOCK) +method=$(TB_METHODS) \
		$(TB_ARGS) $(subst $(SWEEP_DIR),$(TB_SWEEP_DIR),$(SWEEP_LAYOUT)); \
	status=$$?; $(PY) -m rwdr.report $(TB_SWEEP_DIR) --expected-seeds $(TB_TRIALS) \
		--title "Tetherball (Fig. 5)" && exit $$status

# Beyond the paper: linear-Gaussian REPS (none, pca, rwpca) on 8 of Gymnasium's continuous-control
# envs, clean and with 60 distractor features, 5 seeds in lockstep, jobs one per core; resumable
# (rerun to continue), then the tables and figure (experiments/gym_benchmark.yaml).
# GYM_ENVS=Pendulum-v1,Hopper-v5 runs a subset; GYM_ARGS=--deep runs PPO instead (one job a seed).
GYM_ENVS ?=
GYM_ARGS ?=
reproduce-gym: $(STAMP)
	$(PY) experiments/gym_benchmark.py run $(if $(GYM_ENVS),--envs $(GYM_ENVS)) $(GYM_ARGS); \
	status=$$?; $(PY) experiments/gym_benchmark.py report $(if $(GYM_ENVS),--envs $(GYM_ENVS)) \
		&& exit $$status

report: $(STAMP)
	$(PY) -m rwdr.report $(SWEEP_DIR) --expected-seeds $(SEEDS)

# The README's generated tables (experiments/readme_tables.py) from committed results;
# make-train-results first reruns `make train` (seed 0) and the same run for seeds
# 0..MAKE_TRAIN_SEEDS-1 in lockstep (one process, each trial bit-identical to its single run)
# into docs/results/make_train/ (metrics.csv, seeds/seed=<k>/metrics.csv, machine.txt); the
# README's table and the slow test's bands (tests/test_readme.py) read those files.
readme-tables: $(STAMP)
	$(PY) experiments/readme_tables.py

MAKE_TRAIN_SEEDS ?= 5
MAKE_TRAIN_OUT := docs/results/make_train
make-train-results: $(STAMP)
	rm -rf outputs/make_train outputs/make_train_seeds
	$(PY) -m rwdr.train $(TRAIN_ARGS) log.progress=false hydra.run.dir=outputs/make_train
	$(PY) -m rwdr.train $(TRAIN_ARGS) seed=0 trials=$(MAKE_TRAIN_SEEDS) log.progress=false \
		hydra.run.dir=outputs/make_train_seeds
	rm -rf $(MAKE_TRAIN_OUT)/seeds && mkdir -p $(MAKE_TRAIN_OUT)
	cp outputs/make_train/metrics.csv $(MAKE_TRAIN_OUT)/metrics.csv
	for k in $$(seq 0 $$(($(MAKE_TRAIN_SEEDS) - 1))); do mkdir -p $(MAKE_TRAIN_OUT)/seeds/seed=$$k && \
		cp outputs/make_train_seeds/seed=$$k/metrics.csv $(MAKE_TRAIN_OUT)/seeds/seed=$$k/ || exit 1; done
	$(PY) -c 'import platform, numpy, torch, threadpoolctl; \
		cpu = [l.split(":")[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")]; \
		print("cpu:", (cpu or [platform.processor()])[0]); print("platform:", platform.platform()); \
		print("torch:", torch.__version__, torch.backends.cpu.get_cpu_capability()); \
		blas = [i for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]; \
		print("numpy:", numpy.__version__, *[" ".join(str(i[k]) for k in ("internal_api", "version", \
		"architecture")) for i in blas])' > $(MAKE_TRAIN_OUT)/machine.txt
	$(PY) experiments/readme_tables.py

clean:
	rm -rf $(VENV) .pytest_cache
