#!/usr/bin/env bash
# Set up qrgraph in ./.venv: the ZBar system library (where root and apt-get are available),
# then the package. With --test, also the test extras and Chromium, which the report tests
# render pages in. Safe to run again; each step that takes long says so first.
set -euo pipefail
cd "$(dirname "$0")/.."

TEST=0
for arg in "$@"; do
    case "$arg" in
        --test) TEST=1 ;;
        *) echo "setup: unknown option $arg (expected --test)" >&2; exit 2 ;;
    esac
done

APT_UPDATED=0
apt_install() {  # apt_install PACKAGE WHY
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        return 1
    fi
    echo "setup: installing $1 with apt-get ($2)"
    if [ "$APT_UPDATED" = 0 ]; then
        apt-get update -qq >/dev/null
        APT_UPDATED=1
    fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1" >/dev/null
}

# ldconfig's whole listing is read before grep looks at it: with `ldconfig -p | grep -q`
# under pipefail, grep's early exit makes ldconfig fail with SIGPIPE, and the check with it.
LIBS="$(ldconfig -p 2>/dev/null || true)"
if ! grep -q 'libzbar\.so\.0' <<<"$LIBS"; then
    if ! apt_install libzbar0 "the ZBar QR decoder"; then
        echo "setup: warning: libzbar0 (ZBar) is missing and cannot be installed here." >&2
        echo "setup: install it with 'sudo apt-get install libzbar0' (Debian/Ubuntu)," >&2
        echo "setup: 'sudo dnf install zbar' (Fedora) or 'brew install zbar' (macOS)." >&2
        echo "setup: until then qrgraph falls back to OpenCV's QR decoder." >&2
    fi
fi

if [ "$TEST" = 1 ] && ! command -v chromium >/dev/null; then
    if ! apt_install chromium "for the report tests, which render pages headless"; then
        echo "setup: warning: chromium is missing; the report rendering tests will be skipped." >&2
        echo "setup: install it with 'sudo apt-get install chromium' (Debian/Ubuntu)." >&2
    fi
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PYTHON" -m venv .venv
fi
EXTRAS=""
[ "$TEST" = 1 ] && EXTRAS="[test,ray]"  # the tests run survey on a real local Ray cluster
if .venv/bin/python -c "import qrgraph" 2>/dev/null && [ "$TEST" = 0 ]; then
    echo "setup: qrgraph is installed in $(pwd)/.venv; checking its dependencies"
else
    echo "setup: installing qrgraph$EXTRAS and its dependencies into .venv (a minute or two the first time)"
fi
.venv/bin/python -m pip install --disable-pip-version-check --progress-bar off -e ".$EXTRAS" \
    | grep -E '^(Collecting|Successfully installed)' | sed 's/^/setup:   /' || true
.venv/bin/python -c "import qrgraph" || { echo "setup: error: qrgraph did not install" >&2; exit 1; }
echo "setup: qrgraph installed in $(pwd)/.venv"
