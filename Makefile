# Two commands for a newcomer: `make repro` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.floodrl-installed

.PHONY: repro real test install lint vega

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# Vega for `dvc plots show` offline comes first; without npm the plots page loads it from DVC's CDN.
repro: $(STAMP)
	-$(MAKE) --no-print-directory vega
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/dvc repro

# The real benchmark on ../shared/data (after `make repro`; one "skipped" line without the data).
real: $(STAMP)
	$(BIN)/python -m pipeline.real

lint: $(STAMP)
	$(BIN)/ruff check floodrl pipeline tests benchmarks scripts
	$(BIN)/mypy floodrl

test: lint
	$(BIN)/python -m pytest -q

# Vega for `dvc plots show` offline (.dvc/plots/template.html loads it from here; git-ignored).
# The versions DVC's own page loads from its CDN (dvc_render.vega.VegaRenderer.SCRIPTS).
VEGA_DIR := .dvc/plots/vendor
VEGA_PACKAGES := vega@5.20.2 vega-lite@5.2.0 vega-embed@6.18.2

vega: $(VEGA_DIR)/vega-embed.min.js

$(VEGA_DIR)/vega-embed.min.js:
	mkdir -p $(VEGA_DIR)
	cd $(VEGA_DIR) && npm pack --silent $(VEGA_PACKAGES) >/dev/null \
		&& for spec in $(VEGA_PACKAGES); do name=$${spec%@*}; \
			tar xzf $$name-$${spec#*@}.tgz --strip-components=2 package/build/$$name.min.js; \
		done && rm -f *.tgz
