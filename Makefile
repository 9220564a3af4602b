# The user's verbs. `make demo` and `make test` work on a fresh machine: both create .venv.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
ENV ?= block
PRESET ?= tiny
VIEWS ?= multi
DATA ?= data/$(ENV)_$(PRESET)_$(VIEWS)
OVERWRITE ?=
export MUJOCO_GL ?= egl

MODEL ?= kpnerf
# A named configuration (kpnerf recipes) instead of MODEL: its run folder takes its name.
RECIPE ?=
RUN ?= runs/$(ENV)_$(or $(RECIPE),$(MODEL))_$(PRESET)

REP ?= kpnerf
METHOD ?= kpnerf
DATA_SINGLE := data/$(ENV)_$(PRESET)_single
DYN ?= runs/$(ENV)_$(REP)_$(PRESET)_dyn
RENDER_RUN = $(if $(filter vae,$(1)),runs/$(ENV)_vae_$(PRESET),runs/$(ENV)_$(1)_$(PRESET))
# eval-mpc: the run (a MODEL or RECIPE name, as REP) whose keypoints and dynamics METHOD plans on.
MPC_REP ?= $(METHOD)
PROTOCOL ?= paper
MPC_OUT ?= runs/mpc_$(ENV)_$(MPC_REP)_$(PROTOCOL)_$(PRESET).json
MPC_DYN ?= runs/$(ENV)_$(MPC_REP)_$(PRESET)_dyn
PY_WHEELS ?= 3.12
WHEELHOUSE ?= wheelhouse

.PHONY: install demo test test-fast test-profile format lint data bench bench-render train-render eval-render table1 train-dyn eval-video \
        figure4 train-vae eval-mpc figure7 reproduce wheelhouse clean help

help:
	@echo "make demo            every stage once at toy scale (CPU; minutes from a fresh clone on 2 cores)"
	@echo "make test            the whole test suite (what CI runs; TEST_WORKERS=auto xdist workers)"
	@echo "make test-fast       the suite without the end-to-end tests marked slow"
	@echo "make test-profile    the suite, then its 30 most expensive tests and fixtures (wall, XLA compiles)"
	@echo "make format / lint   ruff's formatter (100 columns) / its checks"
	@echo "make data ENV=block PRESET=tiny|paper VIEWS=multi|single [OVERWRITE=1]"
	@echo "make train-render ENV=block MODEL=kpnerf|kpnerf_nolocal|nerf|nerf_lowdim PRESET=tiny|paper"
	@echo "make train-render ENV=block RECIPE=bound-block   a named configuration (kpnerf recipes)"
	@echo "make eval-render ENV=block MODEL=kpnerf PRESET=tiny"
	@echo "make table1 PRESET=tiny|paper [TABLE1_ARGS=...]   all four fields on both tasks -> experiments/results/table1/"
	@echo "make train-dyn ENV=block REP=kpnerf|nerf|vae PRESET=tiny|paper   F_dyn on the single-view data"
	@echo "make eval-video ENV=block REP=kpnerf PRESET=tiny   video-prediction PSNR per step (Fig. 4-5)"
	@echo "make train-vae ENV=block PRESET=tiny   the 2-D VAE baseline"
	@echo "make eval-mpc ENV=block METHOD=kpnerf|nerf|vae|oracle|random|oracle_keypoints PRESET=tiny   image-goal MPC (Fig. 7)"
	@echo "make eval-mpc MPC_REP=bound-block PROTOCOL=paper|best   plan on a recipe's run under a protocol"
	@echo "make figure4 / make figure7 PRESET=tiny|paper   -> experiments/results/figure4/, figure7/"
	@echo "make reproduce       every stage of the paper on one GPU (resumable) -> runs/reproduce"
	@echo "make wheelhouse PY_WHEELS=3.12   wheels an offline GPU host needs beyond its jax stack"
	@echo "make bench           env-steps/s, rendered frames/s, frames at default vs highest matmul precision"
	@echo "make bench-render    train-render rays/s and fraction of the matmul rate"

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

# WHEELS=DIR: an offline host whose $(PY) already has jax, flax, optax, orbax and chex (a GPU
# image). The wheels of `make wheelhouse` go to $(SITE) and the package runs from src/, no venv.
ifneq ($(strip $(WHEELS)),)
SITE := .cache/site
PYRUN := PYTHONPATH=$(CURDIR)/$(SITE):$(CURDIR)/src $(PY)
KPNERF := $(PYRUN) -m kpnerf_jax
install: $(SITE)/.stamp
$(SITE)/.stamp: $(wildcard $(WHEELS)/*.whl)
	@ls $(WHEELS)/*.whl >/dev/null 2>&1 || { echo "no wheels in $(WHEELS): run make wheelhouse on a networked machine"; exit 1; }
	rm -rf $(SITE) && $(PY) -m pip install -q --no-index --no-deps --no-compile --target $(SITE) $(WHEELS)/*.whl
	$(PYRUN) -c "import jax, flax, optax, orbax.checkpoint, chex, mujoco.mjx, trimesh, tqdm, imageio, matplotlib"
	touch $@
else
PYRUN := $(BIN)/python
KPNERF := $(BIN)/kpnerf
install: $(STAMP)
endif

demo: export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0
demo: install
	$(KPNERF) data --env block --preset tiny --out runs/demo/block --overwrite
	$(KPNERF) show-data runs/demo/block --out runs/demo/block_contact_sheet.png
	$(KPNERF) data --env door --preset tiny --out runs/demo/door --overwrite
	$(KPNERF) show-data runs/demo/door --out runs/demo/door_contact_sheet.png
	rm -rf runs/demo/block_kpnerf
	$(KPNERF) train-render --data runs/demo/block --model kpnerf --steps 60 --warmup 20 --out runs/demo/block_kpnerf
	$(KPNERF) eval-render --run runs/demo/block_kpnerf --data runs/demo/block
	$(KPNERF) data --env block --preset tiny --views single --out runs/demo/block_single --overwrite
	rm -rf runs/demo/block_kpnerf_dyn
	$(KPNERF) train-dyn --run runs/demo/block_kpnerf --data runs/demo/block_single --out runs/demo/block_kpnerf_dyn
	$(KPNERF) eval-video --run runs/demo/block_kpnerf --dyn runs/demo/block_kpnerf_dyn --data runs/demo/block --horizon 8
	$(KPNERF) eval-mpc --env block --method kpnerf --run runs/demo/block_kpnerf --dyn runs/demo/block_kpnerf_dyn \
	  --data runs/demo/block_single --protocol paper --trials 4 --steps 10 --out runs/demo/mpc_block_kpnerf.json
	@echo "demo done: pictures and JSON under runs/demo"

# The suite runs as one pytest process that spreads its tests over TEST_WORKERS xdist workers
# (auto: one per core), a module's tests on one worker so that its module fixtures build once
# (conftest.py: the groups). One folder for the run (KPNERF_TEST_RUN), made here and removed after:
# the compilation cache its workers share, so that every run starts cold. Every compiled XLA:CPU
# executable keeps memory mappings; the suite was once split over processes for Linux's default
# vm.max_map_count (65,530), but with its compiles now fewer a worker ends near 10,000
# (`make test-profile` prints the most).
TEST_WORKERS ?= auto
PYTEST = $(PYRUN) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup
define in_a_run_folder
	@run=$$(mktemp -d "$${TMPDIR:-/tmp}/kpnerf-test-XXXXXX") && trap 'rm -rf "$$run"' EXIT && \
	export KPNERF_TEST_RUN="$$run" && start=$$(date +%s) && $(1) && \
	echo "$@: $$(( $$(date +%s) - start )) s"
endef

test: install
	$(call in_a_run_folder,$(PYTEST))

test-fast: install
	$(call in_a_run_folder,$(PYTEST) -m "not slow")

# Where the time goes: wall time and XLA compiles per test and fixture (tests/_profile.py).
test-profile: install
	rm -rf runs/test-profile
	KPNERF_TEST_PROFILE=$(CURDIR)/runs/test-profile $(MAKE) test
	$(PYRUN) tests/_profile.py runs/test-profile --top 30 | tee runs/test-profile/top.txt

format: install
	$(BIN)/ruff format src tests experiments

lint: install
	$(BIN)/ruff check src tests experiments
	$(BIN)/ruff format --check src tests experiments

data: install
	$(KPNERF) data --env $(ENV) --preset $(PRESET) --views $(VIEWS) --out $(DATA) $(if $(OVERWRITE),--overwrite)
	$(KPNERF) show-data $(DATA)

bench: install
	$(KPNERF) bench sim --out runs/bench_sim.json
	$(KPNERF) bench precision --sizes 64 --out runs/bench_precision.json

bench-render: install
	$(KPNERF) bench render --preset $(PRESET) --out runs/bench_render_$(PRESET).json

DATA_MULTI := data/$(ENV)_$(PRESET)_multi

$(DATA_MULTI)/meta.json:
	$(MAKE) data ENV=$(ENV) PRESET=$(PRESET) VIEWS=multi

train-render: install $(DATA_MULTI)/meta.json
	$(KPNERF) train-render --env $(ENV) --data $(DATA_MULTI) $(if $(RECIPE),--recipe $(RECIPE),--model $(MODEL)) --preset $(PRESET) --out $(RUN) $(if $(wildcard $(RUN)/config.json),--resume)

eval-render: install
	$(KPNERF) eval-render --run $(RUN) --data $(DATA_MULTI)

table1: install
	$(PYRUN) experiments/table1.py --preset $(PRESET) $(TABLE1_ARGS)

$(DATA_SINGLE)/meta.json:
	$(MAKE) data ENV=$(ENV) PRESET=$(PRESET) VIEWS=single

train-dyn: install $(DATA_SINGLE)/meta.json
	$(KPNERF) train-dyn --run $(call RENDER_RUN,$(REP)) --data $(DATA_SINGLE) --preset $(PRESET) --out $(DYN) \
	  $(if $(wildcard $(DYN)/config.json),--resume)

eval-video: install
	$(KPNERF) eval-video --run $(call RENDER_RUN,$(REP)) --dyn $(DYN) --data $(DATA_MULTI) \
	  --horizon $(if $(filter tiny,$(PRESET)),8,20)

train-vae: install $(DATA_SINGLE)/meta.json
	$(KPNERF) train-vae --data $(DATA_SINGLE) --preset $(PRESET) --out runs/$(ENV)_vae_$(PRESET) \
	  $(if $(wildcard runs/$(ENV)_vae_$(PRESET)/config.json),--resume)

eval-mpc: install $(DATA_SINGLE)/meta.json
	$(KPNERF) eval-mpc --env $(ENV) --method $(METHOD) --preset $(PRESET) --data $(DATA_SINGLE) \
	  $(if $(filter kpnerf nerf vae,$(METHOD)),--run $(call RENDER_RUN,$(MPC_REP)) --dyn $(MPC_DYN)) \
	  --protocol $(PROTOCOL) \
	  --out $(MPC_OUT)

# The paper's experiments through `kpnerf reproduce` (each stage resumes what the last left).
REPRO_OUT ?= runs/reproduce
REPRO_DIR = $(if $(filter paper,$(PRESET)),$(REPRO_OUT),$(REPRO_OUT)_$(PRESET))
figure4: STAGES = data table1 figure4
figure7: STAGES = data table1 figure4 figure7
figure4: PICTURES = figure5_*.png
figure7: PICTURES = figure6_*.gif
figure4 figure7: install
	$(KPNERF) reproduce --preset $(PRESET) --out $(REPRO_DIR) --stages $(STAGES) $(REPRO_ARGS)
	$(if $(filter paper,$(PRESET)),mkdir -p experiments/results/$@ && cp $(addprefix $(REPRO_DIR)/results/,\
	  $@.json $@.png $(PICTURES)) experiments/results/$@/,@echo "results in $(REPRO_DIR)/results")

reproduce: install
	$(KPNERF) reproduce --preset paper --out $(REPRO_OUT) $(REPRO_ARGS)

# Wheels for an offline GPU host (Python $(PY_WHEELS), x86-64) beyond its preinstalled jax, flax,
# optax, orbax and chex (tensorboardX needs only protobuf, which orbax brings): install there with
#   pip install --no-index --no-deps --target /tmp/site wheelhouse/*.whl; export PYTHONPATH=/tmp/site:$$PWD/src
wheelhouse:
	rm -rf $(WHEELHOUSE) && mkdir -p $(WHEELHOUSE)
	$(PY) -m pip download -q --no-deps --only-binary=:all: --python-version $(PY_WHEELS) --implementation cp \
	  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
	  --platform manylinux2014_x86_64 -d $(WHEELHOUSE) \
	  "mujoco>=4.0,<4.1" "mujoco-core>=4.0,<4.1" "mujoco-mjx>=3.17,<4.1" "trimesh>=4" "tqdm>=4.66" "imageio>=2.34" "dm-pix>=0.4" "tensorboardX>=2.6,<3"
	@ls $(WHEELHOUSE)

clean:
	rm -rf runs .cache .pytest_cache
