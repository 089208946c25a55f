# Two entry points: `make demo` (the main job) and `make test`. Each builds .venv when missing,
# with every extra (GUI, NI, VISA, Dask, test tools): a core `pip install .` is smaller.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint figures bench gui screenshots clean clean-cache

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,all]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/afm-lab demo --out runs/demo --overwrite

# Lint and type-check first; pytest runs last so its closing line ends the output.
test: lint
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check afm_lab tests
	$(BIN)/mypy

figures: $(STAMP)
	$(BIN)/afm-lab figures --out runs/figures --overwrite

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

gui: $(STAMP)
	$(BIN)/afm-lab gui

# The README's and docs/gui.md's screenshots: every panel at the default size and at
# 1024x768 (the smallest supported screen), live on the virtual AFM; the banner without NI.
screenshots: $(STAMP)
	mkdir -p runs
	for size in default 1024x768; do rm -f runs/screenshots.ini; \
	  if [ $$size = default ]; then name='{panel}.png'; opt=''; else name="{panel}_$$size.png"; opt="--size $$size"; fi; \
	  $(BIN)/afm-lab gui --backend sim --settings runs/screenshots.ini --screenshot "docs/screenshots/$$name" \
	    --exit-after-s 40 --overwrite $$opt || exit 1; done
	rm -f runs/screenshots.ini
	$(BIN)/afm-lab gui --backend ni --settings runs/screenshots.ini --screenshot docs/screenshots/no_ni_runtime.png \
	  --exit-after-s 1 --size 1024x768 --overwrite

# numba's cache only notices changes to the file a kernel is defined in; after editing a
# kernel another module inlines (sim/physics/forces.py, sim/physics/kernels.py), drop the cache.
clean-cache:
	find afm_lab -name '*.nbi' -delete -o -name '*.nbc' -delete

clean: clean-cache
	rm -rf $(VENV) runs .pytest_cache .hypothesis
