#!/usr/bin/env bash
# Creates (once) the project's virtual environment in .venv and installs exactly what
# requirements.lock pins, every file checked against its sha256 hash, then the project itself
# (editable, no dependencies).  Re-running is cheap: pip runs again only when requirements.lock
# (the dependencies) or pyproject.toml (the project's own entry points and metadata) changed since
# the last successful install.  Regenerate the lock with scripts/lock.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "[bootstrap] creating .venv with $("$py" --version)" >&2
  "$py" -m venv .venv
fi
key="$(cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)"
stamp=".venv/.installed-lock-$key"
if [ ! -f "$stamp" ]; then
  echo "[bootstrap] installing requirements.lock (hash-checked) into .venv" >&2
  # --no-deps: the lock is complete, so pip must not resolve anything on its own.
  .venv/bin/python -m pip install --quiet --disable-pip-version-check \
    --require-hashes --no-deps -r requirements.lock
  # setuptools and wheel come from the lock, so the build needs no unpinned isolated install.
  .venv/bin/python -m pip install --quiet --disable-pip-version-check \
    --no-deps --no-build-isolation -e .
  # fails when pyproject.toml requires something the lock lacks: run scripts/lock
  if ! .venv/bin/python -m pip check >&2; then
    echo "[bootstrap] the installed set does not satisfy pyproject.toml; regenerate the lock" \
         "with scripts/lock and commit requirements.lock" >&2
    exit 1
  fi
  rm -f .venv/.installed-*
  touch "$stamp"
fi
