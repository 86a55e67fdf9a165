# Two commands on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test repeat bench paper lock clean web browser

$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c requirements.lock -e '.[test]'
	touch $(STAMP)

# The browser dashboard (client_web/): npm packages from the lock file, then the Vite build
# that the API serves at /, and the test build (with the test hook, dist-test/) that the
# browser tests serve. Neither node_modules nor the builds are committed.
WEB_DEPS := client_web/node_modules/.package-lock.json
WEB_DIST := client_web/dist/index.html
WEB_TEST_DIST := client_web/dist-test/index.html
WEB_SRC := client_web/index.html client_web/vite.config.js $(wildcard client_web/src/*) $(wildcard client_web/src/pose/*)

$(WEB_DEPS): client_web/package.json client_web/package-lock.json
	cd client_web && npm ci --no-audit --no-fund
	touch $(WEB_DEPS)

$(WEB_DIST): $(WEB_DEPS) $(WEB_SRC)
	cd client_web && npm run build

$(WEB_TEST_DIST): $(WEB_DEPS) $(WEB_SRC)
	cd client_web && npm run build:test

web: $(WEB_DIST)

# ARGS go to `dmp-coach up`: make run ARGS="--api-port 8001 --zenoh-port 7448 --data-dir /tmp/dmp"
run: $(STAMP) $(WEB_DIST)
	$(BIN)/dmp-coach up $(ARGS)

# Debian's Chromium for the browser tests (Playwright's own browser download is not used).
browser:
	@command -v chromium >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq chromium fonts-liberation; }

test: $(STAMP) $(WEB_DIST) $(WEB_TEST_DIST) browser
	$(BIN)/ruff check server robot_sim tests
	$(BIN)/ruff format --check server robot_sim tests
	$(BIN)/lint-imports
	cd client_web && npm test
	$(BIN)/python -m pytest

# every test file alone (a pytest process each), ROUNDS times; goes on where it stopped
ROUNDS ?= 20
repeat: $(STAMP) $(WEB_DIST) $(WEB_TEST_DIST) browser
	$(BIN)/python -m tests.support.repeat run --rounds $(ROUNDS) --results out/repeat

bench: $(STAMP)
	$(BIN)/dmp-coach bench tick --robot talos_left_arm --json -

paper: $(STAMP)
	$(BIN)/dmp-coach paper out/paper

# Regenerate the lock file from the current venv (run after changing pyproject.toml).
lock:
	$(BIN)/python -m pip freeze --exclude-editable | grep -v '^-e ' > requirements.lock

clean:
	rm -rf $(VENV) out artifacts .pytest_cache
