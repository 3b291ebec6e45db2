# Two commands: `make demo` (the main job on the shipped defaults) and `make test`. Both create or update .venv
# from the pinned requirements; with nothing changed, set-up is a timestamp check.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
ZIP := dist/sdvae-$(VERSION).zip
SRC := $(shell git ls-files '*.py' '*.toml' 2>/dev/null | grep -v '^tests/')

.PHONY: venv build test demo clean lint

venv: $(STAMP)

$(STAMP): requirements.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.txt
	@touch $(STAMP)

build: $(ZIP)

$(ZIP): $(STAMP) $(SRC)
	$(PY) tools/build_extension.py --output-dir dist

test: $(ZIP)
	SDVAE_EXTENSION_ZIP=$(ZIP) $(PY) -m pytest -q tests $(PYTEST_ARGS)

demo: $(ZIP)
	$(PY) scripts/demo.py --zip $(ZIP) --out out/demo

lint: $(STAMP)
	$(PY) -m ruff check . && $(PY) -m ruff format --check .

clean:
	rm -rf dist build out .pytest_cache
