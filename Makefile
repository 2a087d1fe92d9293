# Every target makes its own virtual environment on first use.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
# A second environment checks the Blender-free core on NumPy 2.x (bpy 5.0.1 needs NumPy 1.26).
VENV_NP2 := .venv-np2
PY_NP2 := $(VENV_NP2)/bin/python
DEMO_OUT ?= demo_output

.PHONY: demo test test-core bench mutate clean

$(VENV)/.ready: pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "bpy==5.0.1" "numpy<2" h5py scipy pytest
	@# Optional: CHOLMOD for the lsq resample (needs SuiteSparse headers: libsuitesparse-dev).
	$(PY) -m pip install -q "scikit-sparse==0.4.16" || echo "note: scikit-sparse not built; lsq uses SuperLU"
	@# The dataset job's 8-bit PNG encoder (4x Blender's image save); without it the job writes
	@# PNG through Blender (job/png.py). OpenCV and Pillow: the tests read the maps with them.
	$(PY) -m pip install -q "numpy<2" "fpng==0.1.0" || echo "note: fpng not installed; png8 maps go through Blender's image save"
	$(PY) -m pip install -q "numpy<2" "opencv-python-headless<4.12" pillow || echo "note: OpenCV / Pillow not installed; their PNG read-back tests are skipped"
	@# a case-insensitive file system for the tests (FUSE; needs libfuse2 and /dev/fuse)
	$(PY) -m pip install -q "fusepy==3.0.1" || echo "note: fusepy not installed; the case-insensitive disk tests are skipped"
	touch $@

$(VENV_NP2)/.ready: pyproject.toml Makefile
	test -x $(PY_NP2) || $(PYTHON) -m venv $(VENV_NP2)
	$(PY_NP2) -m pip install -q --upgrade pip
	$(PY_NP2) -m pip install -q "numpy>=2" scipy h5py pytest
	$(PY_NP2) -m pip install -q "numpy>=2" "fpng==0.1.0" || echo "note: fpng not installed; png8 needs Blender here"
	$(PY_NP2) -m pip install -q "fusepy==3.0.1" || echo "note: fusepy not installed; the case-insensitive disk tests are skipped"
	touch $@

demo: $(VENV)/.ready
	$(PY) blender_scripts/bake_dataset.py --demo $(DEMO_OUT)
	$(PY) blender_scripts/demo.py --out $(DEMO_OUT)/pipeline

test: $(VENV)/.ready test-core
	$(PY) -m pytest -q

test-core: $(VENV_NP2)/.ready
	$(PY_NP2) -m pytest -q -m "not blender_binary" tests/core

# the other PNG encoders the bench measures beside fpng and Blender's (optional)
$(VENV)/.bench-ready: $(VENV)/.ready Makefile
	$(PY) -m pip install -q "numpy<2" "imagecodecs<2026.2" isal || echo "note: imagecodecs / isal not installed; the bench leaves them out"
	touch $@

bench: $(VENV)/.ready $(VENV_NP2)/.ready $(VENV)/.bench-ready
	$(PY) bench/run.py --out BENCHMARKS.md

# Mutation testing of the NumPy core (mutmut; not part of `make test`): see tests/MUTATION.md
# the mutants `make mutate` runs (mutmut's name patterns; MUTANTS= for every mutant of
# [tool.mutmut] only_mutate): the job's modules, align, annot and files (tests/MUTATION.md; a
# whole run is 3,600 mutants, hours on 2 cores; the session-6 run took a sample)
MUTANTS ?= 'densebody_addon.job.options.*' \
	'densebody_addon.job.frames.*' \
	'densebody_addon.job.folder.*' \
	'densebody_addon.job.lock.*' \
	'densebody_addon.job.events.*' \
	'densebody_addon.core.align.*' \
	'densebody_addon.core.annot.*' \
	'densebody_addon.core.files.*'

mutate: $(VENV_NP2)/.ready
	$(PY_NP2) -m pip install -q "mutmut==3.8.1"
	rm -rf mutants
	$(VENV_NP2)/bin/mutmut run $(MUTANTS) || true
	$(VENV_NP2)/bin/mutmut results --all true > mutation_results.txt || true
	$(PY_NP2) tests/mutation_report.py mutation_results.txt

clean:
	rm -rf $(VENV) $(VENV_NP2) $(DEMO_OUT) .pytest_cache mutants mutation_results.txt
