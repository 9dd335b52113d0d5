#!/usr/bin/env bash
# Refresh the lock files from pyproject.toml: exact versions and the sha256 of every file of
# each pinned release, for `pip install --require-hashes` (scripts/setup.sh, the Dockerfile, CI).
#
#   bash scripts/lock.sh                    # keep today's pins where they still fit; add what is new
#   bash scripts/lock.sh --upgrade          # move every package to its newest allowed release
#   bash scripts/lock.sh --upgrade-package fastapi   # move one package
#
# requirements/test.lock: core + every extra + the build backend (what the tests and CI install);
# requirements/serve.lock: core + serve + postgres + the build backend (scripts/run.sh, the image),
# at the same versions as test.lock; requirements/pip.lock: pip itself (setup.sh installs it
# first). Resolved by uv (a few seconds; it reads hashes from the
# index instead of downloading every file) against PyPI, for CPython 3.11 on Linux x86_64.
# uv only writes the locks: pip installs them (pip here takes torch from the local wheel disk).
set -euo pipefail
cd "$(dirname "$0")/.."
tools="${LAMP_LOCK_VENV:-${TMPDIR:-/tmp}/lamp-lock-tools}"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x "$tools/bin/uv" ]; then
  "$PY" -m venv "$tools"
  "$tools/bin/python" -m pip install -q "uv==0.13.8"
fi
compile() {
  "$tools/bin/uv" pip compile --quiet --generate-hashes --prerelease disallow --python-version 3.11 \
    --python-platform x86_64-manylinux_2_28 \
    --custom-compile-command "bash scripts/lock.sh" pyproject.toml requirements/build.in "$@"
}
extras_all=(--extra serve --extra import --extra bench --extra postgres --extra test)
compile "${extras_all[@]}" -o requirements/test.lock "$@"
compile --extra serve --extra postgres -c requirements/test.lock -o requirements/serve.lock "$@"
"$tools/bin/uv" pip compile --quiet --generate-hashes --python-version 3.11 --custom-compile-command "bash scripts/lock.sh" \
  requirements/pip.in -o requirements/pip.lock "$@"
echo "lock.sh: requirements/test.lock, serve.lock and pip.lock written"
