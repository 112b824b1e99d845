# Single entry point. `make demo` sets up and runs the main job, `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
SCENE ?= mitsuba_scenes/shafts_point.xml

.PHONY: setup demo test test-slow references agreement accuracy bench report skips
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install_llvm.sh scripts/install_chromium.sh
	bash scripts/install_llvm.sh
	bash scripts/install_chromium.sh   # headless browser of the report test (skipped without)
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

demo: setup
	$(VENV)/bin/epi-scatter demo $(SCENE)

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

references: setup   # volpath + oracle references of every scene (tens of minutes)
	$(PY) -m validation.ground_truth --all

agreement: setup    # oracle vs volpath table: reports/oracle_agreement.md
	$(PY) -m validation.agreement

accuracy: setup     # ours vs the oracle per scene: reports/accuracy.md, _aa.md (supersampled), _512.md
	$(VENV)/bin/epi-scatter accuracy -o reports/accuracy
	$(VENV)/bin/epi-scatter accuracy --subpixels 4 -o reports/accuracy_aa
	$(VENV)/bin/epi-scatter accuracy --res 512 --scenes shafts_point spot_window -o reports/accuracy_512

bench: setup        # warm 512x512 frame (and from new cameras); time against error: reports/bench/
	$(PY) -m validation.bench frame -o reports/bench_frame_512.json
	$(PY) -m validation.bench frame --moving -o reports/bench_frame_512_moving.json
	$(PY) -m validation.bench sweep --mode full -o reports/bench

report: setup       # HTML report of every scene at 256x256, PNGs only: reports/report/index.html
	$(VENV)/bin/epi-scatter report --res 256 --no-exr -o reports/report

skips: setup        # time with and without the skips, per scene and for a camera sequence: reports/skips.md
	$(PY) -m validation.skips -o reports/skips
