# The two commands a fresh machine needs: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Every package `make` installs, pinned with hashes (the project's dependencies plus the test extra,
# for CPython 3.11 on x86_64 Linux), so a fresh clone gets exactly what CI tested. pip installs from
# it alone; pyproject.toml's ranges only say what `make lock` may choose.
LOCK := requirements.lock
# The lock tool lives in its own venv inside .venv, so it is not part of the tested set.
UV_VERSION := 0.13.15
UV := $(VENV)/lock-tool/bin/uv

.PHONY: run test venv browser lock clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

# A package dropped from the lock stays in an existing .venv until `make clean`; a fresh clone
# (CI) has exactly the lock.
$(STAMP): $(LOCK) pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

venv: $(STAMP)

# Regenerating the lock is a deliberate change, committed on its own with the tests run on it:
# `make lock` after editing pyproject.toml's dependencies keeps every other pin it can;
# `make lock LOCK_FLAGS=--upgrade` moves everything to the newest releases pyproject allows.
LOCK_FLAGS ?=
$(UV):
	$(PYTHON) -m venv $(VENV)/lock-tool
	$(VENV)/lock-tool/bin/python -m pip install --quiet uv==$(UV_VERSION)

lock: | $(UV)
	$(UV) pip compile pyproject.toml --extra test --python-version 3.11 \
	  --python-platform x86_64-unknown-linux-gnu --generate-hashes --quiet \
	  --custom-compile-command 'make lock' $(LOCK_FLAGS) -o $(LOCK)

# Browser tests drive Debian's Chromium; Playwright's own browser download cannot work here.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing chromium with apt-get"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	  || echo "warning: could not install chromium; browser tests will be skipped"; }

run: $(STAMP)
	$(VENV)/bin/mothership serve

# The suite runs on two workers; the browser tests run afterwards on their own, so a real browser,
# a console and its twins never compete with the rest for the two cores. No test is retried: a
# test that passes only on a second try is a bug (in the code or in the test), to be fixed, not hidden.
test: $(STAMP) browser
	$(PY) -m pytest -n 2 --dist loadfile -q -m "not browser"
	$(PY) -m pytest -q -m browser

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
