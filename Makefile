# The CenterSnap course. Quick start (see README.md):
#   make lab    set everything up if needed, then open JupyterLab on notebooks/
#   make test   set everything up if needed, then run the unit tests and every notebook in fast mode
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.csnap-setup
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libtcmalloc-minimal4
TCMALLOC := $(firstword $(wildcard /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 /usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4 /usr/lib/libtcmalloc_minimal.so.4))
# the fast allocator (measured: ~2x faster auto-encoder steps) and headless EGL rendering
RUN := env PYOPENGL_PLATFORM=egl $(if $(TCMALLOC),LD_PRELOAD=$(TCMALLOC))
FAST := CSNAP_FAST=1 MPLBACKEND=Agg
# pytest runs two workers (and two notebook kernels) at once on 2 cores: one thread each avoids the
# OpenMP oversubscription that otherwise slows torch down many times
ONE_THREAD := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
PORT ?= 8888
# the Jupyter kernel of the course venv, under its own name (the notebooks' metadata names it)
KERNEL := csnap-course

.PHONY: setup system-packages lab test unit notebooks student course weights ship-weights int8-weights bench lint clean-data

setup: system-packages $(STAMP)

system-packages:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else \
	    echo "Missing Debian packages for headless rendering and the fast allocator:$$missing"; \
	    echo "Install them with:  sudo apt-get install -y$$missing   and run make again."; exit 1; \
	  fi; \
	fi

$(STAMP): environment.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r environment.txt
	$(PY) -m pip install -q --no-deps -e .
	$(PY) -m ipykernel install --sys-prefix --name $(KERNEL) --display-name "Python 3 (CenterSnap course)" >/dev/null
	@touch $(STAMP)
	@echo "set-up complete: $(VENV)"

# the notebooks come from this repository: trust them, so that JupyterLab shows their saved 3D views
# (scripted HTML) and widgets without re-running them; JupyterLab hides those in untrusted notebooks
lab: setup
	$(VENV)/bin/jupyter trust notebooks/[0-9][0-9]_*.ipynb
	$(RUN) $(VENV)/bin/jupyter lab --notebook-dir=notebooks --ip=127.0.0.1 --port=$(PORT) --no-browser \
	  $(if $(filter 0,$(shell id -u)),--allow-root)

# tiny data + weights once (shared by the notebooks and the demo test), the student copies, then the unit
# tests, every notebook (a wrong solution fails it) and every student copy in one pytest run, two at a time
test: setup student
	$(FAST) $(RUN) $(PY) -m csnap_lib.train --preset tiny --quick-eval 0
	$(FAST) $(ONE_THREAD) $(RUN) CSNAP_EXPECT_SOLVED=1 $(PY) -m pytest -q -n 2 --nbmake --nbmake-timeout=900 --durations=30 \
	  tests notebooks student

# the student copies: student/NN_*.ipynb with every solution replaced by a stub (git-ignored)
student: setup
	$(PY) -m csnap_lib.exercises student --out student

unit: setup
	$(FAST) $(ONE_THREAD) $(RUN) $(PY) -m pytest -q -n 2 tests

notebooks: setup
	$(FAST) $(ONE_THREAD) $(RUN) $(PY) -m pytest -q -n 2 --nbmake --nbmake-timeout=900 notebooks

# execute every notebook in place in course mode, top to bottom, in order (outputs are committed, with the
# widgets' state, so that a saved notebook shows its sliders before a kernel runs)
course: setup
	@for nb in notebooks/[0-9][0-9]_*.ipynb; do \
	  echo "== $$nb"; \
	  MPLBACKEND=module://matplotlib_inline.backend_inline $(RUN) $(VENV)/bin/jupyter nbconvert --to notebook \
	    --execute --inplace --ExecutePreprocessor.timeout=7200 --ExecutePreprocessor.store_widget_state=True "$$nb" || exit 1; \
	done

# generate the course data and train your own auto-encoder and CenterSnap network into data_small/trained/: the
# network's epochs, then its steps with BatchNorm folded (notebook 07); a network of yours from before those
# steps existed is only fine-tuned (the shipped weights in data_small/weights/ stay; CSNAP_WEIGHTS=trained
# makes the course use yours)
weights: setup
	$(RUN) $(PY) -m csnap_lib.train --preset course

# replace the shipped weights and MANIFEST.json with your trained ones (evaluates them on the test split)
ship-weights: setup
	$(RUN) $(PY) -m csnap_lib.weights ship --preset course
	CSNAP_WEIGHTS=shipped $(RUN) $(PY) -m csnap_lib.evaluate --preset course --split test --precision fp32 --json results/course_test_shipped.json
	$(RUN) $(PY) -m csnap_lib.weights ship --preset course --figures results/course_test_shipped.json
	$(MAKE) int8-weights

# the int8 weights belong to one float network: shipping a new one drops them, and this makes them again
int8-weights: setup
	$(RUN) $(PY) -m csnap_lib.train.int8 finetune --preset course --out results/int8_course.pt
	$(RUN) $(PY) -m csnap_lib.train.int8 ship --preset course results/int8_course.pt

bench: setup
	@mkdir -p results
	$(RUN) $(PY) -m csnap_lib.bench --json results/bench.json
	@# pytest exits 5 when no test is marked slow: nothing to run is not a failure
	$(RUN) $(PY) -m pytest -q -m slow tests; rc=$$?; if [ $$rc = 5 ]; then echo "no test is marked slow"; else exit $$rc; fi

lint: setup
	$(VENV)/bin/ruff check csnap_lib tests

clean-data:
	rm -rf data_small/tiny data_small/course data_small/paper data_small/trained data_small/cache
