# pvbench: `make demo` and `make test` do all the set-up on a fresh machine.
VENV ?= .venv
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test clean models encoder

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

$(TEST_STAMP): $(STAMP)
	VENV=$(VENV) EXTRAS=all bash scripts/setup.sh
	touch $(TEST_STAMP)

setup: $(STAMP)

## make demo: install the core, then run pvbench's main job on a small profile
demo: $(STAMP)
	VENV=$(VENV) bash scripts/demo.sh

## make test: install the core and every extra, then run the whole test suite
test: $(TEST_STAMP)
	$(VENV)/bin/python -m pytest -q -n auto --dist loadfile

## regenerate the bundled models (byte-identical)
models: $(STAMP)
	$(VENV)/bin/python -m pvbench.assets.build_models

## regenerate the packaged pretrained encoder (renders 522 images, then 30 minutes to 2 hours on 2 cores; resumable)
encoder: $(STAMP)
	$(VENV)/bin/pvbench pretrain --out assets/encoders/geometry-w0.5.pt --resume

clean:
	rm -rf $(VENV) workspace .pytest_cache
