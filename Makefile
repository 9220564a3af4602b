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
RUN ?= runs/$(ENV)_$(MODEL)_$(PRESET)

.PHONY: install demo test data bench bench-render train-render eval-render table1 clean help

help:
	@echo "make demo            tiny datasets of both tasks and their contact sheets (CPU, ~2 min)"
	@echo "make test            the test suite"
	@echo "make data ENV=block PRESET=tiny|paper VIEWS=multi|single [OVERWRITE=1]"
	@echo "make train-render ENV=block MODEL=kpnerf|kpnerf_nolocal|nerf|nerf_lowdim PRESET=tiny|paper"
	@echo "make eval-render ENV=block MODEL=kpnerf PRESET=tiny"
	@echo "make table1 PRESET=tiny|paper   all four fields on both tasks -> experiments/results/table1.*"
	@echo "make bench           env-steps/s and rendered frames/s on the default JAX device"
	@echo "make bench-render    train-render rays/s and fraction of the matmul rate"

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

install: $(STAMP)

demo: install
	$(BIN)/kpnerf data --env block --preset tiny --out runs/demo/block --overwrite
	$(BIN)/kpnerf show-data runs/demo/block --out runs/demo/block_contact_sheet.png
	$(BIN)/kpnerf data --env door --preset tiny --out runs/demo/door --overwrite
	$(BIN)/kpnerf show-data runs/demo/door --out runs/demo/door_contact_sheet.png
	rm -rf runs/demo/block_kpnerf
	$(BIN)/kpnerf train-render --data runs/demo/block --model kpnerf --steps 300 --out runs/demo/block_kpnerf
	$(BIN)/kpnerf eval-render --run runs/demo/block_kpnerf --data runs/demo/block

test: install
	$(BIN)/python -m pytest -q

data: install
	$(BIN)/kpnerf data --env $(ENV) --preset $(PRESET) --views $(VIEWS) --out $(DATA) $(if $(OVERWRITE),--overwrite)
	$(BIN)/kpnerf show-data $(DATA)

bench: install
	$(BIN)/kpnerf bench sim --out runs/bench_sim.json

bench-render: install
	$(BIN)/kpnerf bench render --preset $(PRESET) --out runs/bench_render_$(PRESET).json

DATA_MULTI := data/$(ENV)_$(PRESET)_multi

$(DATA_MULTI)/meta.json:
	$(MAKE) data ENV=$(ENV) PRESET=$(PRESET) VIEWS=multi

train-render: install $(DATA_MULTI)/meta.json
	$(BIN)/kpnerf train-render --env $(ENV) --data $(DATA_MULTI) --model $(MODEL) --preset $(PRESET) --out $(RUN) $(if $(wildcard $(RUN)/config.json),--resume)

eval-render: install
	$(BIN)/kpnerf eval-render --run $(RUN) --data $(DATA_MULTI)

table1: install
	$(BIN)/python experiments/table1.py --preset $(PRESET)

clean:
	rm -rf runs .cache .pytest_cache
