# funcbin — every target depends on the venv; `make install` is a no-op when it is current.
PY      := .venv/bin/python
STAMP   := .venv/.installed
CONFIG  ?= configs/datasets/default.yaml
DATASET ?= data/default
JOBS    ?= 2

.PHONY: install dataset parts test lint train trials bench bench-datagen bench-train bench-infer bench-estimator clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

parts: $(STAMP)
	.venv/bin/funcbin parts make --out labels/parts

dataset: $(STAMP)
	.venv/bin/funcbin dataset --config $(CONFIG) --out $(DATASET) --workers $(JOBS) --resume

test: $(STAMP)
	.venv/bin/ruff check .
	$(PY) -m pytest -q tests

lint: $(STAMP)
	.venv/bin/ruff check .

train: $(STAMP)
	.venv/bin/funcbin train --config $$($(PY) -c "import torch;print('configs/train/paper.yaml' if torch.cuda.is_available() else 'configs/train/cpu_small.yaml')") --dataset $(DATASET) --out runs/train

trials: $(STAMP)
	.venv/bin/funcbin trials --config configs/trials/default.yaml --oracle --out runs/trials

bench: bench-datagen bench-train bench-infer bench-estimator

bench-datagen: $(STAMP)
	$(PY) bench/bench_datagen.py

bench-train: $(STAMP)
	$(PY) bench/bench_train.py

bench-infer: $(STAMP)
	$(PY) bench/bench_infer.py

bench-estimator: $(STAMP)
	$(PY) bench/bench_estimator.py

clean:
	rm -rf .venv build *.egg-info
