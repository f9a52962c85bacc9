# Two entry points for a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0

.PHONY: venv test demo bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

venv: $(PY)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[test]'

test: venv
	$(PY) -m pytest

# demo: tiny RAFT-Stereo, ros_dcb objective, trained on the synthetic source domain
# (photo textures; settings from benchmarks/recipe.py, ~3 min of training on one core
# with one data-loading worker on the other), then EPE / best-constant-guess ratios on
# held-out in-domain scenes, the photo-validation and target domains, and the real
# Motorcycle pair by the real-pair protocol of benchmarks/recipe.py (resized to the
# training scene width). OMP_NUM_THREADS=1 by default (the tiny model is
# overhead-bound, and one thread is immune to oversubscription on a shared machine).
DEMO_OUT ?= runs/demo
DEMO_THREADS ?= 1
demo: venv
	$(PY) -m pip install -q -e '.[test,train,data]'
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) examples/train.py --model raft_stereo --config tiny --objective ros_dcb \
	    --dataset synthetic --synthetic-samples 100000 --augment off --num-workers 1 --batch-size 4 --steps 360 \
	    --lr 2e-3 --train-iters 8 --valid-iters 16 --log-every 40 --val-every 0 --ckpt-every 360 --progress plain \
	    --out $(DEMO_OUT) --overwrite
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) benchmarks/recipe.py --checkpoint $(DEMO_OUT)/checkpoint.pt \
	    --valid-iters 16 --real motorcycle --out-json $(DEMO_OUT)/ratios.json
	@echo "checkpoint: $(DEMO_OUT)/checkpoint.pt  ratios: $(DEMO_OUT)/ratios.json  TensorBoard: $(DEMO_OUT)/tensorboard"

bench: venv
	$(PY) benchmarks/loss_speed.py

clean:
	rm -rf $(VENV) build *.egg-info
