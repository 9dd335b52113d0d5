#!/usr/bin/env bash
# Set up (if needed) and start the service with the simulated demo site
# (built on first start, cached under ./data). Extra arguments go to `lamp serve`.
# Installs only what serving needs (requirements/serve.lock); scripts/test.sh adds the rest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh serve
. .venv/bin/activate
exec lamp serve "$@"
