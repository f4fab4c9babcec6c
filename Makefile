# Two commands on a fresh machine with only Python 3.11+: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: demo test bench system-deps clean

# MuJoCo's offscreen renderer needs EGL with Mesa's software driver (Debian packages).
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL.so.1' || ! ls /usr/lib/x86_64-linux-gnu/dri 2>/dev/null | grep -q swrast; then \
	  echo "installing the renderer's Debian packages (libegl1, libegl-mesa0, libgl1-mesa-dri)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri) \
	  || { echo "could not install the renderer's packages: run this as root or install them by hand"; exit 1; }; \
	fi

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: system-deps $(STAMP)
	$(VENV)/bin/vmrrt demo --out results/demo

test: system-deps $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_world.py --quick

clean:
	rm -rf $(VENV) results
