#!/usr/bin/env bash
# One-step install on a fresh Debian machine: headless GL libraries, a venv in .venv, posebank with
# every extra (runtime, export/train side with the CPU torch wheel, test tools), qemu-user for the CPU-portability
# test, PostgreSQL for the replica tests, Debian's chromium for the /ui browser tests. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6"
# qemu-user: the test suite runs the int8 default on an emulated AVX2-only CPU (tests/model_export/test_int8_portability.py)
# postgresql: the replica tests start a throw-away server (tests/service/postgres_server.py); the package also
# makes the unprivileged 'postgres' user it runs as when the tests run as root.
# chromium: the /ui page's tests drive it headless with Playwright (tests/service/ui; never `playwright install`);
# fonts-liberation (only a recommendation of chromium's, which --no-install-recommends skips): text in its screenshots
TEST_PACKAGES="postgresql chromium fonts-liberation"
[ "$(uname -m)" = x86_64 ] && TEST_PACKAGES="$TEST_PACKAGES qemu-user"
missing=$(for p in $GL_PACKAGES $TEST_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  # shellcheck disable=SC2086
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
fi

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch is pinned to 2.13.0 (the CPU wheel on this machine's disk) in pyproject.toml.
.venv/bin/python -m pip install -q -e ".[train,dev,bench]"
echo "posebank installed in .venv ($(.venv/bin/python -c 'import service; print(service.__version__)'))"
