#!/usr/bin/env bash
# Set up (if needed) and start the service with the simulated demo site
# (built on first start, cached under ./data). Extra arguments go to `lamp serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec lamp serve "$@"
