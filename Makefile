# Two entry points for a fresh clone: `make demo` and `make test`.
# Also: `make test-fast` (the unit tests, no end-to-end runs or research scripts) and
# `make docs` (the HTML pages, docs/_build/html/index.html; warnings are errors) and `make dist`
# (the wheel and the sdist under dist/).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0

.PHONY: venv test test-fast docs demo bench dist clean

$(PY):
	$(PYTHON) -m venv $(VENV)

venv: $(PY)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[test]'

# The docs extra lets the suite build the pages once (tests/test_docs_api.py: every public name has
# an entry, no script from the network); without it that one test is skipped.
test: venv
	@$(PY) -m pip install -q -e '.[docs]' || echo "make test: the docs extra is not installed; the built-docs check is skipped"
	$(PY) -m pytest

test-fast: venv
	$(PY) -m pytest -m "not e2e and not research"

docs: venv
	$(PY) -m pip install -q -e '.[docs]'
	$(PY) -m sphinx -W --keep-going -q docs docs/_build/html
	@echo "docs: docs/_build/html/index.html"

# demo: tiny RAFT-Stereo, ros_dcb objective (the paper's), trained on the synthetic source
# domain (photo textures; the CPU recipe measured with benchmarks/recipe.py (tag studies-v2) over five seeds:
# batch 4, lr 2e-3 reached over the first quarter of the schedule, 360 steps, ~3 min of
# training on one core with one data-loading worker on the other), then metrics and EPE / best-constant-guess ratios on held-out in-domain scenes,
# the photo-validation and target domains and the real Motorcycle pair (seen at the
# training scene width: examples/evaluate.py --width auto). OMP_NUM_THREADS=1 by default
# (the tiny model is overhead-bound, and one thread is immune to oversubscription).
DEMO_OUT ?= runs/demo
DEMO_THREADS ?= 1
# The test extra has everything the demo needs (scikit-image for the photos and the real pair);
# `pip install -e '.[train]'` adds TensorBoard scalars and tqdm bars (not needed here: ~30 s).
demo: venv
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) examples/train.py --model raft_stereo --config tiny --objective ros_dcb \
	    --dataset synthetic --synthetic-samples 100000 --augment off --num-workers 1 --batch-size 4 --steps 360 \
	    --lr 2e-3 --warmup 0.25 --train-iters 8 --valid-iters 16 --log-every 40 --val-every 0 --ckpt-every 360 --progress plain \
	    --out $(DEMO_OUT) --overwrite
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) examples/evaluate.py --checkpoint $(DEMO_OUT)/checkpoint.pt \
	    --dataset synthetic synthetic_val synthetic_target motorcycle --num-samples 32 --valid-iters 16 \
	    --width auto --save-images 2 --out $(DEMO_OUT)/eval
	@echo "checkpoint: $(DEMO_OUT)/checkpoint.pt  metrics: $(DEMO_OUT)/eval/metrics.json  PNGs: $(DEMO_OUT)/eval/<dataset>/"

# dist: dist/stepreg-<version>-py3-none-any.whl and dist/stepreg-<version>.tar.gz, checked by twine
# (install the wheel anywhere: pip install dist/stepreg-*.whl)
dist: venv
	$(PY) -m pip install -q -e '.[dist]'
	rm -rf dist
	$(PY) -m build --outdir dist .
	$(PY) -m twine check --strict dist/*

bench: venv
	$(PY) benchmarks/step_speed.py

clean:
	rm -rf $(VENV) build dist *.egg-info docs/_build
