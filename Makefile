# One-command set-up: every target creates the virtual environment and installs the project first.
VENV ?= .venv
PY := $(VENV)/bin/python
# the project alone (what `make demo` needs) and, on top, its test extra (what `make test` needs)
RUNTIME_STAMP := $(VENV)/.installed-runtime-stamp
STAMP := $(VENV)/.installed-stamp
# A second, non-Python MCAP reader (TypeScript @mcap/core) for the recording cross-check test;
# optional: without node/npm the test skips with its reason.
NODE_DIR := .cache/node
NODE_STAMP := $(NODE_DIR)/.installed-stamp

.PHONY: demo test bench clean

$(RUNTIME_STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $(RUNTIME_STAMP)

$(STAMP): $(RUNTIME_STAMP)
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(RUNTIME_STAMP)
	$(VENV)/bin/streamcap demo

$(NODE_STAMP):
	@mkdir -p $(NODE_DIR)
	@if command -v npm >/dev/null 2>&1; then \
	  npm install --silent --no-audit --no-fund --prefix $(NODE_DIR) @mcap/core@2 fzstd@0 protobufjs@7 >/dev/null 2>&1 \
	    && touch $(NODE_STAMP) || echo "note: npm install of @mcap/core failed; its test will skip"; \
	else echo "note: npm not found; the @mcap/core cross-reader test will skip"; fi

test: $(STAMP) $(NODE_STAMP)
	STREAMCAP_NODE_MODULES=$(CURDIR)/$(NODE_DIR)/node_modules $(PY) -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
