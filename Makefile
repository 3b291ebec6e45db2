# Two commands: `make demo` (the main job on the shipped defaults) and `make test`. Both create or update .venv
# from the pinned requirements; with nothing changed, set-up is a timestamp check.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' blender_manifest.toml)
ZIP := dist/sdvae-$(VERSION).zip
SRC := $(shell git ls-files '*.py' '*.toml' 2>/dev/null | grep -v '^tests/')

# The face model: the shared archive where there is one (tests and CI), else the upstream download.
ICT_ARCHIVE ?= $(wildcard ../shared/assets/ict-facekit/FaceXModel.tar.xz)

CORPUS ?= data/corpus

RUN ?= runs/default

# Blender 4.5 LTS (what farms run): a second venv holding bpy 4.5.18 only; the rest comes from .venv through a
# .pth file, so it costs one wheel. `make test-blender45` runs the Blender tests on it (CI runs it after `make test`).
VENV45 := .venv45
PY45 := $(VENV45)/bin/python
STAMP45 := $(VENV45)/.installed
BLENDER_TESTS := $(wildcard tests/test_blender_*.py) tests/test_extension_package.py

.PHONY: venv venv45 build test test-blender45 demo facemodel corpus default-checkpoint edit-head age-estimator scan-denoiser clean lint bench-farm

venv: $(STAMP)

$(STAMP): requirements.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.txt
	@touch $(STAMP)

$(STAMP45): $(STAMP) requirements-blender45.txt
	@test -x $(PY45) || $(PYTHON) -m venv $(VENV45)
	$(PY) -c "import sysconfig; print(sysconfig.get_paths()['purelib'])" > \
		"$$($(PY45) -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/sdvae-main-venv.pth"
	$(PY45) -m pip install --disable-pip-version-check -q --no-deps -r requirements-blender45.txt
	@touch $(STAMP45)

venv45: $(STAMP45)

build: $(ZIP)

$(ZIP): $(STAMP) $(SRC) $(wildcard sdvae_addon/checkpoints/*)
	$(PY) tools/build_extension.py --output-dir dist

test: $(ZIP)
	SDVAE_EXTENSION_ZIP=$(ZIP) $(PY) -m pytest -q tests $(PYTEST_ARGS)

test-blender45: $(ZIP) $(STAMP45)
	SDVAE_EXTENSION_ZIP=$(ZIP) $(PY45) -m pytest -q $(BLENDER_TESTS) $(PYTEST_ARGS)

facemodel: $(STAMP)
	$(PY) -m sdvae_addon fetch ict-facekit $(if $(ICT_ARCHIVE),--from-file $(ICT_ARCHIVE))

demo: $(ZIP) facemodel
	$(PY) scripts/demo.py --zip $(ZIP) --out out/demo

# The stored corpus (corpus v3) validates, selects and evaluates; training draws fresh identities (--stream).
corpus: $(STAMP) facemodel
	$(PY) -m sdvae_addon synth --out $(CORPUS) --identities 400 --seed 0

# The default checkpoint's recipe (corpus v3; about 11 minutes on a quiet 2-core AMD EPYC, fp32 where bf16 is emulated;
# its training reproduced the shipped file's tensors bit for bit there):
# a PCA-initialised linear path (--basis latent) beside the convolutions, 250 steps with everything trained
# (--train-basis), the last step's weights (best.safetensors would be step 0, PCA itself, by 0.00005 mm of
# validation RMSE; the last step fills scan holes and edits better: README), its prior, the decoder's local output
# stage fitted in closed form on 200 fresh stream identities (model/refine.py; 6 minutes here), the shipped export
# (--force: this target replaces the tracked sdvae_addon/checkpoints/default.safetensors on purpose).
default-checkpoint: $(STAMP)
	$(PY) -m sdvae_addon train --data $(CORPUS) --out $(RUN) --basis latent --channels 8 16 32 64 128 128 \
		--lr 1e-4 --train-basis --steps 250
	$(PY) -m sdvae_addon prior --run $(RUN)/checkpoint.safetensors --data $(CORPUS)
	$(PY) -m sdvae_addon refine --run $(RUN)/checkpoint.safetensors --data $(CORPUS) \
		--out $(RUN)/refined.safetensors --identities 200 --workers 2
	$(PY) -m sdvae_addon export --run $(RUN)/refined.safetensors --name default --force

# The shipped edit head (the local part of residual edits, model/edit_head.py): 600 fresh stream identities,
# about 6.5 minutes here, generation on 2 workers included; independent of the checkpoint's weights.
edit-head: $(STAMP)
	$(PY) -m sdvae_addon edit-head --data $(CORPUS) --identities 600 --workers 2 \
		--out sdvae_addon/checkpoints/default.edit.safetensors

# The age estimator fit-scan holds the detail fit's age at when no age is given (fit/age_estimate.py): fitted on the
# corpus' captures and the generator's expected maps of them (rendered: about 8 minutes here).
age-estimator: $(STAMP)
	$(PY) -m sdvae_addon age-estimator --data $(CORPUS) --out sdvae_addon/checkpoints/default.age.json

# The scan denoiser fit-scan applies to its last extraction (fit/denoise.py): 48 synthetic scans (cached in
# runs/denoiser-cache, so a rerun only trains; about 8 s a scan) and 2,000 Adam steps (5.5 min here).
scan-denoiser: $(STAMP)
	$(PY) -m sdvae_addon scan-denoiser --out sdvae_addon/checkpoints/scan_denoiser.safetensors \
		--cache runs/denoiser-cache

lint: $(STAMP)
	$(PY) -m ruff check . && $(PY) -m ruff format --check .

clean:
	rm -rf dist build out .pytest_cache
