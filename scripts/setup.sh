#!/usr/bin/env bash
# Set up qrgraph in ./.venv: the ZBar system library (where root and apt-get are available),
# then the package with its test extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! { ldconfig -p 2>/dev/null | grep -q 'libzbar\.so\.0'; }; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing libzbar0 with apt-get"
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libzbar0 >/dev/null
    else
        echo "setup: warning: libzbar0 (ZBar) is missing and cannot be installed here." >&2
        echo "setup: install it with 'sudo apt-get install libzbar0' (Debian/Ubuntu)," >&2
        echo "setup: 'sudo dnf install zbar' (Fedora) or 'brew install zbar' (macOS)." >&2
        echo "setup: until then qrgraph falls back to OpenCV's QR decoder." >&2
    fi
fi

# Chromium renders the audit report in its test; without it that test is skipped.
if ! command -v chromium >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing chromium with apt-get (for the report rendering test)"
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
    else
        echo "setup: warning: chromium is missing; the report rendering test will be skipped." >&2
        echo "setup: install it with 'sudo apt-get install chromium' (Debian/Ubuntu)." >&2
    fi
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]'
echo "setup: qrgraph installed in $(pwd)/.venv"
