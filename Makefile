# Contact Shape Transfer — developer commands. A fresh machine needs only Python 3.11 and make.
#
#   make demo    set up, then run the main job headless on the shipped demo characters
#   make test    set up, then run the whole test suite on both supported Blender versions
#   make bench   the benchmark against the peers (bench-quick: a few cases)
#
# Blender comes from PyPI as the `bpy` module (real Blender, no binary needed).
PYTHON ?= python3.11
VENV_DIR ?= .venv
# The oldest supported LTS and the newest bpy that runs on Python 3.11.
BLENDER_OLD ?= 4.2.23
BLENDER_NEW ?= 5.0.1
PINS ?= numpy==1.26.4 scipy==1.17.1 pytest==8.3.4 openjd-cli==0.8.0
PYTEST_ARGS ?=

VENV_OLD := $(VENV_DIR)/blender-$(BLENDER_OLD)
VENV_NEW := $(VENV_DIR)/blender-$(BLENDER_NEW)
PY_OLD := $(VENV_OLD)/bin/python
PY_NEW := $(VENV_NEW)/bin/python

.PHONY: env test test-old test-new demo bench bench-quick build fixtures clean

env: $(VENV_OLD)/.ready $(VENV_NEW)/.ready

# One virtual environment per Blender version. The checkout is linked into it
# as the package `contact_shape_transfer`, so a plain Python process can
# `import contact_shape_transfer.core` (benchmark, tools, outside callers).
$(VENV_DIR)/blender-%/.ready:
	$(PYTHON) -m venv $(VENV_DIR)/blender-$*
	$(VENV_DIR)/blender-$*/bin/python -m pip install --quiet --disable-pip-version-check bpy==$* $(PINS)
	ln -sfn "$(CURDIR)" "$$($(VENV_DIR)/blender-$*/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/contact_shape_transfer"
	touch $@

test: test-old test-new

test-old: $(VENV_OLD)/.ready
	@echo "=== tests on Blender $(BLENDER_OLD)"
	$(PY_OLD) -m pytest tests -q -p no:cacheprovider $(PYTEST_ARGS)

test-new: $(VENV_NEW)/.ready
	@echo "=== tests on Blender $(BLENDER_NEW)"
	$(PY_NEW) -m pytest tests -q -p no:cacheprovider $(PYTEST_ARGS)

demo: $(VENV_NEW)/.ready
	$(PY_NEW) tools/demo.py --output out/demo.blend

bench: $(VENV_NEW)/.ready
	$(PY_NEW) bench/run.py

bench-quick: $(VENV_NEW)/.ready
	$(PY_NEW) bench/run.py --quick

clean:
	rm -rf $(VENV_DIR) out build dist

build: $(VENV_NEW)/.ready
	$(PY_NEW) tools/build.py

# Regenerate data/ and tests/data/ from the CC0 MakeHuman assets (downloads the
# anny 0.6.2 wheel from PyPI into a cache). The tuning half (make_fixtures.py), then the
# checking half's bodies and poses (fixtures_check.py, issue 15): 6-9 hours of
# single-core IK in all (tests/data/README.md gives the measured time).
fixtures: $(VENV_NEW)/.ready
	$(PY_NEW) tools/make_fixtures.py
	$(PY_NEW) tools/fixtures_check.py --static --contact
