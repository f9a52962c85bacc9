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

# demo: tiny RAFT-Stereo, ros_dcb objective, 200 steps at batch 2 on the synthetic
# set (CPU, ~2-4 min), then metrics on held-out target-domain scenes and the
# Motorcycle pair; OMP_NUM_THREADS=1 by default (the tiny model is overhead-bound,
# and one thread is immune to oversubscription on a shared machine).
DEMO_OUT ?= runs/demo
DEMO_THREADS ?= 1
demo: venv
	$(PY) -m pip install -q -e '.[test,train,data]'
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) examples/train.py --model raft_stereo --config tiny --objective ros_dcb \
	    --dataset synthetic --batch-size 2 --steps 200 --lr 4e-4 --train-iters 8 --valid-iters 16 \
	    --log-every 25 --val-every 100 --ckpt-every 50 --progress plain --out $(DEMO_OUT) --overwrite
	OMP_NUM_THREADS=$(DEMO_THREADS) $(PY) examples/evaluate.py --checkpoint $(DEMO_OUT)/checkpoint.pt \
	    --dataset synthetic_target motorcycle --num-samples 32 --valid-iters 16 --save-images 4 --out $(DEMO_OUT)/eval
	@echo "checkpoint: $(DEMO_OUT)/checkpoint.pt  PNGs: $(DEMO_OUT)/eval/<dataset>/  TensorBoard: $(DEMO_OUT)/tensorboard"

bench: venv
	$(PY) benchmarks/loss_speed.py

clean:
	rm -rf $(VENV) build *.egg-info
