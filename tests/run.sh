#!/usr/bin/env bash
# The test command of the README and of CI: install the project with its test
# tools into .venv (created if missing) and run the whole suite.
# Extra arguments go to pytest (e.g. `bash tests/run.sh -k signing`).
set -euo pipefail
cd "$(dirname "$0")/.."

# The installs are quiet (-q) and take a minute or two: one line per phase says what is going on.
say() { echo "tests/run.sh: $*"; }

if [ -z "${VIRTUAL_ENV:-}" ]; then
  if [ ! -d .venv ]; then
    say "creating .venv"
    python3 -m venv .venv
  fi
  # shellcheck disable=SC1091
  . .venv/bin/activate
fi
say "upgrading pip in $(dirname "$(dirname "$(command -v python)")")"
python -m pip install -q --upgrade pip >/dev/null
say "installing the project with its test tools, torch, psycopg and the MOT metrics (.[dev,train,postgres,eval]; the longest step)"
python -m pip install -q -e '.[dev,train,postgres,eval]'
# TrackEval (the ground station's MOT metrics) without its opencv-python pin: see pyproject.toml's `eval` extra
python -m pip install -q --no-deps trackeval==1.3.0
# The official nuScenes devkit is the reference for the format and the metrics.
# Its pins fight numpy 2, so it goes in without its dependencies, plus what it
# really imports (tests/requirements-devkit.txt).
say "installing the official nuScenes devkit (tests/requirements-devkit.txt)"
python -m pip install -q --no-deps -r tests/requirements-devkit.txt
# The live page is tested in real headless Chromium (Debian's package); as root on Debian, install it.
if ! command -v chromium >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  say "installing Chromium (apt-get) for the live-page tests"
  (apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && \
    apt-get install -y -q chromium >/dev/null 2>&1; }) || echo "tests/run.sh: could not install chromium" >&2
elif ! command -v chromium >/dev/null 2>&1; then
  say "no Chromium and not root on Debian: the live-page browser tests will be skipped"
fi
# The PostgreSQL store is tested against a real server that the tests start (initdb in a temporary folder):
# Debian's postgresql and PostGIS (postgresql-postgis: the PostGIS of the release's default PostgreSQL, 15 on
# Debian 12); as root on Debian, install them.
if [ -z "$(ls /usr/lib/postgresql/*/bin/initdb 2>/dev/null)" ] || \
   [ -z "$(ls /usr/share/postgresql/*/extension/postgis.control 2>/dev/null)" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    say "installing PostgreSQL and PostGIS (apt-get) for the store tests"
    pg="postgresql postgresql-postgis"
    # shellcheck disable=SC2086
    (apt-get install -y -q $pg >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && \
      apt-get install -y -q $pg >/dev/null 2>&1; }) || echo "tests/run.sh: could not install $pg" >&2
  else
    say "no PostgreSQL server or PostGIS and not root on Debian: the PostgreSQL store tests will be skipped"
  fi
fi

say "running pytest (about 5 minutes on 2 cores)"
set +e
python -m pytest -q -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "tests/run.sh: pytest collected no tests: that is a failure, not a pass" >&2
  exit 1
fi
exit "$rc"
