# Two commands on a fresh machine with only Python 3.11+: `make demo` and `make test`.
# Installs are pinned by constraints.txt (the versions the suite passed on); `make upgrade` refreshes it.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test bench upgrade system-deps clean

# MuJoCo's offscreen renderer needs EGL with Mesa's software driver (Debian packages).
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL.so.1' || ! ls /usr/lib/x86_64-linux-gnu/dri 2>/dev/null | grep -q swrast; then \
	  echo "installing the renderer's Debian packages (libegl1, libegl-mesa0, libgl1-mesa-dri)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri) \
	  || { echo "could not install the renderer's packages: run this as root or install them by hand"; exit 1; }; \
	fi

$(STAMP): pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

demo: system-deps $(STAMP)
	$(VENV)/bin/vmrrt demo --out results/demo

# two pytest-xdist workers: compiling (single-threaded in XLA) overlaps on the two cores; tests/conftest.py groups
# the tests and puts the longest groups first (--no-loadscope-reorder keeps that order)
test: system-deps $(STAMP)
	$(PY) -m pytest -v --durations=30 -n 2 --dist loadgroup --no-loadscope-reorder

bench: $(STAMP)
	$(PY) benchmarks/run.py

# Newest versions allowed by pyproject.toml in a scratch venv; the suite must pass there before
# constraints.txt is rewritten from it (then `make test` reinstalls from the new pins).
upgrade: system-deps
	rm -rf .venv-upgrade
	python3 -m venv .venv-upgrade
	.venv-upgrade/bin/python -m pip install -q --upgrade pip
	.venv-upgrade/bin/python -m pip install -q --upgrade -e '.[test]'
	.venv-upgrade/bin/python -m pytest -q
	(echo "# Versions the suite passed on (Python 3.11, 2-core CPU): used by make test / make demo; refresh with make upgrade."; \
	 .venv-upgrade/bin/python -m pip freeze --exclude-editable | grep -v '^#') > constraints.txt
	rm -rf .venv-upgrade
	@echo "constraints.txt refreshed; run make test to reinstall from it"

clean:
	rm -rf $(VENV) .venv-upgrade results/demo
