#!/usr/bin/env bash
# Makes sure Debian's headless Chromium is installed, for the browser tests
# (tests/service/test_viewer_browser.py, which drive it over the DevTools protocol: no
# chromedriver).  Installs the Debian package `chromium` when it is missing and this runs as
# root; never downloads a browser from anywhere else.  Exit 0 when `chromium` is on PATH
# afterwards, 1 (with the reason) otherwise.
set -uo pipefail
find_chromium() {
  command -v chromium || command -v chromium-browser || true
}
if [ -n "$(find_chromium)" ]; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "ensure_chromium: chromium is not installed and this is not root; install Debian's" \
       "package: sudo apt-get install -y chromium" >&2
  exit 1
fi
if ! command -v apt-get >/dev/null; then
  echo "ensure_chromium: chromium is not installed and there is no apt-get here; install" \
       "Chromium from your system's packages" >&2
  exit 1
fi
echo "ensure_chromium: installing Debian's chromium" >&2
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y --no-install-recommends chromium >&2; then
  apt-get update >&2 && apt-get install -y --no-install-recommends chromium >&2
fi
if [ -z "$(find_chromium)" ]; then
  echo "ensure_chromium: apt-get did not provide chromium" >&2
  exit 1
fi
"$(find_chromium)" --version >&2 || true
exit 0
