# earlywarn: the two commands of the README are `make study` and `make test`.
# Both install everything first (Debian packages for headless rendering and the single-node
# Slurm of the cluster test, a pinned venv).
SHELL := /bin/bash
PY := .venv/bin/python
CORES ?= 2
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup study test lint clean-results

.setup-done: pyproject.toml constraints.txt scripts/setup.sh
	bash scripts/setup.sh
	touch $@

# the tests also need the single-node Slurm's Debian packages (scripts/setup.sh test)
.setup-test-done: pyproject.toml constraints.txt scripts/setup.sh
	bash scripts/setup.sh test
	touch .setup-done $@

setup: .setup-done

# `make study PROFILE=slurm` sends the jobs to a Slurm cluster (workflow/profiles/slurm). A lock
# left by a killed run is cleared first (scripts/study.py says so), and incomplete jobs rerun.
PROFILE ?= default
study: .setup-done
	$(PY) scripts/study.py --cores $(CORES) --profile workflow/profiles/$(PROFILE) $(SNAKEMAKE_ARGS)

test: .setup-test-done
	$(PY) -m pytest -q -p no:cacheprovider --durations=25 tests

lint: .setup-done
	.venv/bin/snakemake --lint
