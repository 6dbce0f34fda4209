# dcsl_jax — every target works on a fresh clone (each depends on setup).
#   make extract [ENV=pointmaze-medium] [METHOD=dcsl|spirl|skimo|bc|dcsl-norelabel|...]
#                [STEPS=..] [RUN=dir] [SEED=0] [DATASET=file] [DATA=dir]
#                [RELABEL_EVERY=..] [N=generated episodes] [BACKEND=mujoco|mjx] [RESUME=1]
#                (RELABEL_EVERY, N, BACKEND: --set relabel.relabel_every, data.generator_episodes,
#                 data.generator_backend)
#                [SEEDS=n] (seeds SEED..SEED+n-1 in one vmapped program; RUN/seed_<s>/ each)
#                [DEVICES=all|N] (split the SEEDS over that many local GPUs; SEEDS a multiple)
#   make downstream [ENV=pointmaze-medium] [METHOD=..] [AGENT=sac|cem] [SEEDS=1] [EPISODES=..]
#                [EXTRACT_RUN=dir] [EXTRACT_STEP=N | ALLOW_PARTIAL=1] (an unfinished EXTRACT_RUN)
#                [EXTRACT_STEPS=..] [RUN=dir] [NUM_ENVS=..] [BACKEND=mjx|mujoco] [RESUME=1]
#                [SET="key=value ..."] (downstream settings, e.g. SET="updates_per_episode=4")
#                [EXTRACT_SET="group.key=value ..."] (settings of that extraction, e.g.
#                "model.hidden=64"; the extraction's fields are named by their group)
#                [DEVICES=all|N] (split the SEEDS over that many local GPUs; SEEDS a multiple)
#                (runs the extraction first, into RUN/extract, when EXTRACT_RUN is not given)
#   make data    [ENV=pointmaze-medium] [N=episodes] [DATA=dir] [BACKEND=mujoco|mjx]
#   (BACKEND=mjx: batched MJX generation, antmaze only -- the GPU path)
#   make paper   TASK=pickplace-rp|...|all [AGENT=sac|cem] [PAPER_OUT=dir] [PAPER_WORK=dir]
#                (a GPU of one's own: the task's whole row -- every method's extraction and
#                 all its downstream cells as one program, the paper's budget -- resumed
#                 where it stopped; TASK=all: every row of Tables 1-3; then redraws
#                 docs/paper_tables.md from PAPER_OUT)
#   make test    [TEST_WORKERS=2] (pytest-xdist workers; 0 = one process)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ENV    ?= pointmaze-medium
SEED   ?= 0
# pytest-xdist workers of `make test` (a file's tests stay on one worker: module fixtures)
TEST_WORKERS ?= 2

opt = $(if $(2),$(1) $(2))

PAPER_OUT  ?= docs/bench_results/paper
PAPER_WORK ?= runs/paper

.PHONY: setup test extract downstream data paper bench-cpu clean-runs provenance
setup: $(STAMP)
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

# .provenance_commit: this checkout's commit for a copy of the tree without .git (the
# device tool's): carry it there with .whl (dcsl_jax/provenance.py)
provenance: setup
	$(PY) -c "from dcsl_jax.provenance import stamp; print(stamp())"

test: setup
	$(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=15

extract: setup
	$(PY) -m dcsl_jax extract --env $(ENV) --seed $(SEED) $(call opt,--method,$(METHOD)) \
	  $(call opt,--steps,$(STEPS)) \
	  $(call opt,--seeds,$(SEEDS)) $(call opt,--devices,$(DEVICES)) \
	  $(call opt,--run,$(RUN)) $(call opt,--dataset,$(DATASET)) $(call opt,--data-dir,$(DATA)) \
	  $(if $(RELABEL_EVERY),--set relabel.relabel_every=$(RELABEL_EVERY)) $(if $(N),--set data.generator_episodes=$(N)) \
	  $(if $(BACKEND),--set data.generator_backend=$(BACKEND)) \
	  $(if $(RESUME),--resume)

downstream: setup
	$(PY) -m dcsl_jax downstream --env $(ENV) --seed $(SEED) $(call opt,--method,$(METHOD)) \
	  $(call opt,--agent,$(AGENT)) \
	  $(call opt,--seeds,$(SEEDS)) $(call opt,--devices,$(DEVICES)) \
	  $(call opt,--episodes,$(EPISODES)) $(call opt,--run,$(RUN)) \
	  $(call opt,--extract-run,$(EXTRACT_RUN)) $(call opt,--extract-steps,$(EXTRACT_STEPS)) \
	  $(call opt,--extract-step,$(EXTRACT_STEP)) $(if $(ALLOW_PARTIAL),--allow-partial) \
	  $(call opt,--num-envs,$(NUM_ENVS)) $(call opt,--backend,$(BACKEND)) \
	  $(call opt,--dataset,$(DATASET)) $(call opt,--data-dir,$(DATA)) $(if $(RESUME),--resume) \
	  $(foreach s,$(SET),--set $(s)) $(foreach s,$(EXTRACT_SET),--extract-set $(s))

data: setup
	$(PY) -m dcsl_jax data --env $(ENV) $(call opt,--episodes,$(N)) $(call opt,--data-dir,$(DATA)) \
	  $(call opt,--backend,$(BACKEND))

paper: setup
	@test -n "$(TASK)" || { echo "make paper: give TASK=<task> or TASK=all"; exit 2; }
	set -e; rows="$(if $(filter all,$(TASK)),$$($(PY) -m dcsl_jax paper tables --rows),$(TASK):$(or $(AGENT),sac))"; \
	for row in $$rows; do \
	  $(PY) -m dcsl_jax paper row --task $${row%%:*} --agent $${row##*:} --gpu --resume \
	    --out $(PAPER_OUT) --work $(PAPER_WORK); \
	done
	$(PY) -m dcsl_jax paper tables $(PAPER_OUT) --out docs/paper_tables.md

bench-cpu: setup
	$(PY) bench/relabel_speed.py --quick
	$(PY) bench/extract_speed.py --quick
