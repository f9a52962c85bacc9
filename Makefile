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

demo: venv
	$(PY) examples/custom_trainer.py

bench: venv
	$(PY) benchmarks/loss_speed.py

clean:
	rm -rf $(VENV) build *.egg-info
