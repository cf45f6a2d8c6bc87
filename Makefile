# One-command set-up: every target creates the virtual environment and installs the project first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# A second, non-Python MCAP reader (TypeScript @mcap/core) for the recording cross-check test;
# optional: without node/npm the test skips with its reason.
NODE_DIR := .cache/node
NODE_STAMP := $(NODE_DIR)/.installed-stamp

.PHONY: demo test test-stress bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/streamcap demo

$(NODE_STAMP):
	@mkdir -p $(NODE_DIR)
	@if command -v npm >/dev/null 2>&1; then \
	  npm install --silent --no-audit --no-fund --prefix $(NODE_DIR) @mcap/core@2 fzstd@0 protobufjs@7 >/dev/null 2>&1 \
	    && touch $(NODE_STAMP) || echo "note: npm install of @mcap/core failed; its test will skip"; \
	else echo "note: npm not found; the @mcap/core cross-reader test will skip"; fi

test: $(STAMP) $(NODE_STAMP)
	STREAMCAP_NODE_MODULES=$(CURDIR)/$(NODE_DIR)/node_modules $(PY) -m pytest -q

# The whole suite with two CPU-burning processes beside it, as on a busy 2-core machine: tests wait
# on events and conditions with generous deadlines, never on fixed sleeps, so it must pass too.
# PYTEST_ARGS narrows it, e.g. make test-stress PYTEST_ARGS=tests/test_client_live.py
test-stress: $(STAMP) $(NODE_STAMP)
	@$(PY) -c 'while True: pass' & b1=$$!; $(PY) -c 'while True: pass' & b2=$$!; \
	trap 'kill $$b1 $$b2' EXIT; \
	STREAMCAP_NODE_MODULES=$(CURDIR)/$(NODE_DIR)/node_modules $(PY) -m pytest -q $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info
