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

.PHONY: install demo test data bench clean help

help:
	@echo "make demo            tiny datasets of both tasks and their contact sheets (CPU, ~2 min)"
	@echo "make test            the test suite"
	@echo "make data ENV=block PRESET=tiny|paper VIEWS=multi|single [OVERWRITE=1]"
	@echo "make bench           env-steps/s and rendered frames/s on the default JAX device"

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

test: install
	$(BIN)/python -m pytest -q

data: install
	$(BIN)/kpnerf data --env $(ENV) --preset $(PRESET) --views $(VIEWS) --out $(DATA) $(if $(OVERWRITE),--overwrite)
	$(BIN)/kpnerf show-data $(DATA)

bench: install
	$(BIN)/kpnerf bench sim --out runs/bench_sim.json

clean:
	rm -rf runs .cache .pytest_cache
