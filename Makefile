# funcbin — every target depends on the venv; `make install` is a no-op when it is current.
PY      := .venv/bin/python
STAMP   := .venv/.installed
CONFIG  ?= configs/datasets/default.yaml
DATASET ?= data/default
JOBS    ?= 2

.PHONY: install lock test-jitter dataset parts test lint train export parts-models trials trials-paper trials-parts bench bench-datagen bench-train bench-infer bench-estimator bench-serve clean

install: $(STAMP)

# requirements.lock: every package at the version CI used (`make lock` writes it anew from
# the venv); constraints.txt: the torch builds on this machine's disk
$(STAMP): pyproject.toml constraints.txt requirements.lock
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -c requirements.lock -e '.[dev]'
	touch $(STAMP)

# the CUDA wheels come with x86_64's torch build only: marked so, the lock installs elsewhere too
lock: $(STAMP)
	{ echo "# every dependency at the version CI used: written by make lock, read by make install"; \
	  $(PY) -m pip freeze --exclude-editable | grep -v '^pip==' | \
	  sed -E "/^(nvidia-|cuda-|triton|embreex)/s/$$/ ; platform_machine == 'x86_64'/"; } > requirements.lock.tmp
	mv requirements.lock.tmp requirements.lock

parts: $(STAMP)
	.venv/bin/funcbin parts make --out labels/parts

dataset: $(STAMP)
	.venv/bin/funcbin dataset --config $(CONFIG) --out $(DATASET) --workers $(JOBS) --resume

test: $(STAMP)
	.venv/bin/ruff check .
	$(PY) -m pytest -q tests

# the physics and training tests under three perturbation seeds (funcbin/jitter.py): a test that
# fails here asserts one chaotic outcome, which another CPU of this kind will not reproduce
JITTER_SEEDS ?= 1 2 3
test-jitter: $(STAMP)
	rc=0; for s in $(JITTER_SEEDS); do \
	  echo "FUNCBIN_SIM_JITTER=$$s"; \
	  FUNCBIN_SIM_JITTER=$$s $(PY) -m pytest -q -m "physics or training" tests || rc=1; done; exit $$rc

lint: $(STAMP)
	.venv/bin/ruff check .

CUDA     = $$($(PY) -c "import torch;print(int(torch.cuda.is_available()))")
MODEL   ?= runs/export/joint.pt
RUN     ?= runs/train_joint
EPOCHS  ?=

# the one model the estimator and the trials need: function regions and whole parts together
# (task joint; docs/experiments/2026-12-17-joint-model.md)
train: $(STAMP)
	.venv/bin/funcbin train --config $$(test $(CUDA) = 1 && echo configs/train/paper.yaml || echo configs/train/cpu_joint.yaml) --task joint --dataset $(DATASET) --out $(RUN) $(if $(EPOCHS),--epochs $(EPOCHS))

export: $(STAMP)
	.venv/bin/funcbin export --checkpoint $(RUN)/last.pt --out $(MODEL) --dataset $(DATASET)

# the built-ins beyond the rods (the plate, the bolt): a dataset, a 4-epoch joint model and
# its export each (about 45 min a part on 2 cores), then 25 piles of trials on model and oracle masks
parts-models: $(STAMP)
	for p in plate bolt; do \
	  $(MAKE) dataset CONFIG=configs/datasets/$$p.yaml DATASET=data/$$p && \
	  $(MAKE) train DATASET=data/$$p RUN=runs/train_$$p EPOCHS=4 && \
	  $(MAKE) export DATASET=data/$$p RUN=runs/train_$$p MODEL=runs/export/$$p.pt || exit 1; done

trials-parts: $(STAMP)
	for p in plate bolt; do \
	  .venv/bin/funcbin trials --config configs/trials/$$p.yaml --model runs/export/$$p.pt --trials 25 --out runs/trials-$$p/model $$(test -f runs/trials-$$p/model/progress/jobs.jsonl && echo --resume) && \
	  .venv/bin/funcbin trials --config configs/trials/$$p.yaml --oracle --trials 25 --out runs/trials-$$p/oracle $$(test -f runs/trials-$$p/oracle/progress/jobs.jsonl && echo --resume) || exit 1; done

# a trials folder that holds piles is continued (trials refuses to overwrite one)
resume_if = $(if $(wildcard $(1)/progress/jobs.jsonl),--resume)

# a quick smoke run (3 piles a rod): too few trials to separate the methods
trials: $(STAMP)
	.venv/bin/funcbin trials --config configs/trials/default.yaml --oracle --out runs/trials $(call resume_if,runs/trials)

# the paper's Tables 1 and 2: 50 piles a rod a method, on model masks, then the oracle reference
trials-paper: $(STAMP)
	.venv/bin/funcbin trials --config configs/trials/paper.yaml --model $(MODEL) --out runs/trials-paper/model $(call resume_if,runs/trials-paper/model)
	.venv/bin/funcbin trials --config configs/trials/paper.yaml --oracle --out runs/trials-paper/oracle $(call resume_if,runs/trials-paper/oracle)

bench: bench-datagen bench-train bench-infer bench-estimator

bench-datagen: $(STAMP)
	$(PY) bench/bench_datagen.py

bench-train: $(STAMP)
	$(PY) bench/bench_train.py

bench-infer: $(STAMP)
	$(PY) bench/bench_infer.py

bench-estimator: $(STAMP)
	$(PY) bench/bench_estimator.py

# a frame through `funcbin serve` over HTTP (needs an exported model: make export)
bench-serve: $(STAMP)
	$(PY) bench/bench_serve.py --model $(MODEL) --dataset $(DATASET)

clean:
	rm -rf .venv build *.egg-info
