# Two commands do all the set-up: `make train` and `make test`. The others run the installed tool.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
GAME ?= DemonAttack
ARGS ?=
RUN ?= runs/$(GAME)-nature-seed0
# Where PyTorch comes from. Empty: the package index pip is configured with. On a machine without a
# GPU, TORCH_INDEX=https://download.pytorch.org/whl/cpu takes PyTorch's small CPU-only wheel instead
# of the multi-GB CUDA one.
TORCH_INDEX ?=

.PHONY: install train resume eval tensorboard test test-learning clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(if $(TORCH_INDEX),$(BIN)/pip install --quiet --disable-pip-version-check --index-url $(TORCH_INDEX) \
		"$$(sed -n 's/^ *"\(torch==[^"]*\)".*/\1/p' pyproject.toml)")
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

install: $(VENV)/.installed

# --resume takes the game from the run itself, so GAME is passed only to new runs.
train: install
	$(BIN)/atari-dqn train $(if $(findstring --resume,$(ARGS)),,--game $(GAME)) $(ARGS)

resume: install
	$(BIN)/atari-dqn train --resume $(RUN) $(ARGS)

eval: install
	$(BIN)/atari-dqn eval $(RUN) $(ARGS)

tensorboard: install
	$(BIN)/tensorboard --logdir $(dir $(RUN))

# `make test` takes 12 to 20 minutes on 2 cores (CI runs it): 11.5 on a later-generation EPYC, 20.4 on
# one of the first Zen generation. `make test-learning` runs each
# successor agent learning Catch to DQN's bar, and minatar-dqn learning MinAtar Breakout. Both run one single-threaded pytest worker per
# core: on 2 cores two one-thread processes do 1.7x the work of one two-thread process.
TEST_WORKERS ?= auto
test: install
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not learning" -n $(TEST_WORKERS) --dist worksteal

test-learning: install
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -m learning -n $(TEST_WORKERS) --dist worksteal

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
