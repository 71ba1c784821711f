# make demo  - create .venv if missing, install torch (pinned) then Bellwether, run the quickstart
# make test  - same venv, run the test suite
# make bench - throughput benchmark against a plain-PyTorch reference loop
# make docs  - the documentation site into site/ (mkdocs build --strict: a broken link or anchor,
#              or a page missing from the nav, fails the build)
# make publish - every benchmark suite at its full budget into results/publish (hours; resumable),
#                then the bench numbers, results/leaderboard/ and results/FINDINGS.md from that store
# make tables  - only the last step: results/leaderboard/ and results/FINDINGS.md from the store
# make check-tables - rebuild them elsewhere and fail unless the committed ones are byte-identical
# make browser - install Chromium (the Debian package) for the browser tests, when missing
PYTHON ?= python3.11
VENV ?= .venv
# torchrl 0.15's compiled extension (prioritized replay) matches this torch; override with care.
TORCH_VERSION ?= 2.14.1
# The tests cover highway-env, Meta-World and the Ray executor, so the venv gets every extra
# (docs included, for make docs); EXTRAS=dev gives a lean venv whose tests of those parts skip
# with the reason.
EXTRAS ?= all
# make test's pytest workers (pytest-xdist; "auto": one per CPU). Each takes a whole test file,
# so a file's module fixtures run once, in tests/conftest.py's order (long tiers first; xdist's
# own reorder is off); TEST_WORKERS=0 runs the tests in this process, in that order.
TEST_WORKERS ?= auto
BIN := $(VENV)/bin
STAMP := $(VENV)/.bellwether-installed-torch-$(TORCH_VERSION)-$(EXTRAS)

# The suites of the published benchmark, run into one store. Re-running the target skips the
# finished runs and resumes the unfinished ones from their checkpoints.
PUBLISH_SUITES ?= generalization-cartpole generalization-frozenlake highway-generalization \
	highway-security metaworld-ml1 security-cartpole security-detectors security-defenses
PUBLISH_RESULTS ?= results/publish
PUBLISH_BENCH := results/bench/throughput.json results/bench/highway_throughput.json

# What builds the published tables from the store (make tables, make check-tables, make publish).
TABLES_ARGS = --results $(PUBLISH_RESULTS) $(addprefix --bench ,$(PUBLISH_BENCH)) \
	$(addprefix --expect ,$(PUBLISH_SUITES))

.PHONY: demo test bench docs publish tables check-tables install clean-results browser

install: $(STAMP)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# torch first, pinned, so that no later requirement lets pip resolve another multi-GB build.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install "torch==$(TORCH_VERSION)"
	$(BIN)/python -m pip install -e ".[$(EXTRAS)]" "torch==$(TORCH_VERSION)"
	touch $@

# The demo's store and leaderboard go to their own git-ignored folder, never over the
# published results/leaderboard/.
DEMO_RESULTS ?= results/demo

demo: install
	$(BIN)/bellwether run suites/quickstart.toml --results $(DEMO_RESULTS)
	@echo "demo leaderboard: $(DEMO_RESULTS)/leaderboard/index.html (a page per suite in" \
		"$(DEMO_RESULTS)/leaderboard/suites/; also leaderboard.md, leaderboard.csv);" \
		"store: $(DEMO_RESULTS)/bellwether.sqlite"

test: install
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# tests/integration/test_leaderboard_browser.py drives headless Chromium and skips, with the
# reason, where `chromium` is not on PATH. As root with apt-get this installs the package;
# otherwise it prints why not and the command to run, and succeeds (nothing to do here).
browser:
	@if command -v chromium >/dev/null 2>&1; then \
		echo "browser: chromium is installed ($$(command -v chromium))"; \
	elif ! command -v apt-get >/dev/null 2>&1; then \
		echo "browser: chromium is missing and apt-get is not available: install Chromium" \
			"with this system's package manager (the browser tests skip without it)"; \
	elif [ "$$(id -u)" != 0 ]; then \
		echo "browser: chromium is missing and this is not root: run" \
			"'sudo apt-get update && sudo apt-get install -y chromium' (the browser tests skip" \
			"without it)"; \
	else \
		echo "browser: installing chromium"; \
		apt-get update && DEBIAN_FRONTEND=noninteractive \
			apt-get install -y --no-install-recommends chromium; \
	fi

bench: install
	$(BIN)/python bench/throughput.py

# NO_MKDOCS_2_WARNING silences Material's end-of-life notice, which is no problem of the pages
docs: install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

publish: install
	status=0; for suite in $(PUBLISH_SUITES); do \
		$(BIN)/bellwether run suites/$$suite.toml --results $(PUBLISH_RESULTS) --no-leaderboard \
			|| status=$$?; \
	done; \
	mkdir -p results/bench; \
	$(BIN)/python bench/throughput.py --json results/bench/throughput.json || status=$$?; \
	$(BIN)/python bench/highway_throughput.py --json results/bench/highway_throughput.json \
		|| status=$$?; \
	$(MAKE) --no-print-directory tables && exit $$status

tables: install
	$(BIN)/bellwether leaderboard $(TABLES_ARGS) --out results/leaderboard \
		--findings results/FINDINGS.md

# The committed tables must be what the committed store (and bench files) give, byte for byte.
# They are rebuilt in a folder beside results/, so that the findings' relative links to the
# suite files come out as they do in results/FINDINGS.md.
check-tables: install
	@dir=$$(mktemp -d ./.check-tables.XXXXXX) && trap 'rm -rf "$$dir"' EXIT && \
	$(BIN)/bellwether leaderboard $(TABLES_ARGS) --out "$$dir/leaderboard" \
		--findings "$$dir/FINDINGS.md" >/dev/null && \
	{ diff -rq results/leaderboard "$$dir/leaderboard" && \
	  diff -u results/FINDINGS.md "$$dir/FINDINGS.md" || \
	  { echo "check-tables: the committed tables are not what $(PUBLISH_RESULTS) gives" \
	    "(make tables rebuilds them)" >&2; exit 1; }; } && \
	echo "check-tables: results/leaderboard/ and results/FINDINGS.md are the store's"

clean-results:
	rm -rf results/bellwether.sqlite* results/leaderboard $(DEMO_RESULTS)
	git checkout -- results/leaderboard 2>/dev/null || true
