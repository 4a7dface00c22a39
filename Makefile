# Two commands do everything on a fresh machine with only Python 3.11:
#   make demo   - create .venv, install, run the main job on its default preset (both
#                 cores through the Ray backend: the same map as the local backend)
#   make test   - create .venv, install (and Chromium for the browser tests where apt-get
#                 allows), run ruff, the strict docs build and the tests
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint docs install chromium clean

install: $(STAMP)

# torch is installed first and pinned: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev,ray,export,report]'
	touch $(STAMP)

# The map report's browser tests drive the system's Chromium (Playwright never downloads
# one): installed here where apt-get and root allow it, else those tests skip and say why.
chromium:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	    { apt-get install -y -q chromium >/dev/null 2>&1 || \
	      { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	  echo "no Chromium (needs root and apt-get): the map report's browser tests will skip"


demo: $(STAMP)
	$(BIN)/mmprl-map --domain walker2d --backend ray

lint: $(STAMP)
	$(BIN)/ruff check .

docs: $(STAMP)
	$(BIN)/mkdocs build --strict --quiet

# pytest exits 5 when it collects nothing; make treats any non-zero exit as failure.
test: lint docs chromium
	$(BIN)/python -m pytest -n 2 --dist loadfile -q

clean:
	rm -rf $(VENV)
