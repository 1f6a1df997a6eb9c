#!/usr/bin/env bash
# The browser the console's tests drive: Debian's headless Chromium and its chromedriver (never a
# browser download of Selenium's or Playwright's own). Installs them when missing (apt-get, as
# root: CI and these machines run as root); does nothing when both are there already.
set -euo pipefail
if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "setup-browser: chromium and chromedriver are missing; install them as root:" >&2
  echo "  apt-get install -y chromium chromium-driver" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -q
apt-get install -y -q --no-install-recommends chromium chromium-driver
chromium --version
