#!/usr/bin/env bash
# The test command of the README and of CI: install the project with its test
# tools into .venv (created if missing) and run the whole suite.
# Extra arguments go to pytest (e.g. `bash tests/run.sh -k signing`).
set -euo pipefail
cd "$(dirname "$0")/.."

if [ -z "${VIRTUAL_ENV:-}" ]; then
  [ -d .venv ] || python3 -m venv .venv
  # shellcheck disable=SC1091
  . .venv/bin/activate
fi
python -m pip install -q --upgrade pip >/dev/null
python -m pip install -q -e '.[dev,train]'
# The official nuScenes devkit is the reference for the format and the metrics.
# Its pins fight numpy 2, so it goes in without its dependencies, plus what it
# really imports (tests/requirements-devkit.txt).
python -m pip install -q --no-deps -r tests/requirements-devkit.txt
# The live page is tested in real headless Chromium (Debian's package); as root on Debian, install it.
if ! command -v chromium >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  (apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && \
    apt-get install -y -q chromium >/dev/null 2>&1; }) || echo "tests/run.sh: could not install chromium" >&2
fi

set +e
python -m pytest -q -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "tests/run.sh: pytest collected no tests: that is a failure, not a pass" >&2
  exit 1
fi
exit "$rc"
