# Two commands do all the set-up: `make train` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
GAME ?= DemonAttack
ARGS ?=

.PHONY: install train test clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

install: $(VENV)/.installed

# --resume takes the game from the run itself, so GAME is passed only to new runs.
train: install
	$(BIN)/atari-dqn train $(if $(findstring --resume,$(ARGS)),,--game $(GAME)) $(ARGS)

test: install
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
