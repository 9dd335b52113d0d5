#!/usr/bin/env bash
# Smoke test of the LAMP service, as CI runs it:
#   start `lamp serve` (or `python -m app serve`) on 127.0.0.1 with the simulated `tiny`
#   demo site and a temporary data dir, wait for /readyz, send a text query and check the
#   answer has a goal pose, a non-empty coarse path and a fine path, send a malformed query
#   and check it gets a 4xx application/problem+json, then stop the server.
#
# Environment: SMOKE_PORT (default: a free port), SMOKE_TIMEOUT (readiness wait, s, default
# 600), SMOKE_PRESET (default tiny), PYTHON (default python3), SMOKE_KEEP=1 keeps the data dir.
set -euo pipefail

PYTHON="${PYTHON:-python3}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TIMEOUT="${SMOKE_TIMEOUT:-600}"
PRESET="${SMOKE_PRESET:-tiny}"
PORT="${SMOKE_PORT:-$("$PYTHON" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
BASE="http://127.0.0.1:${PORT}"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/lamp-smoke.XXXXXX")"
LOG="$WORK/server.log"
SERVER_PID=""

cleanup() {
  local rc=$?
  if [[ -n "$SERVER_PID" ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    for _ in $(seq 1 50); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.2; done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  if [[ $rc -ne 0 ]]; then
    echo "smoke: FAILED (rc=$rc); last server log lines:" >&2
    tail -n 40 "$LOG" >&2 2>/dev/null || true
  fi
  [[ "${SMOKE_KEEP:-0}" == "1" ]] && echo "smoke: kept $WORK" >&2 || rm -rf "$WORK"
  exit $rc
}
trap cleanup EXIT INT TERM

if command -v lamp >/dev/null 2>&1 && lamp serve --help >/dev/null 2>&1; then
  SERVE=(lamp serve)
else
  SERVE=("$PYTHON" -m app serve)
fi

echo "smoke: starting '${SERVE[*]}' on $BASE (demo preset $PRESET, data dir $WORK/data)"
(
  cd "$ROOT"
  # lamp serve's default worker count (one per core): /readyz is ready only once every worker
  # is (app/workers.py), so the queries below may land on any of them. LAMP_WORKERS chooses.
  export LAMP_DATA_DIR="$WORK/data" LAMP_DEMO_PRESET="$PRESET" LAMP_VIEWER=0 LAMP_LOG_LEVEL=info
  exec "${SERVE[@]}" --host 127.0.0.1 --port "$PORT"
) >"$LOG" 2>&1 &
SERVER_PID=$!

echo "smoke: waiting up to ${TIMEOUT}s for /readyz (the simulated demo site is built on first start)"
deadline=$(( $(date +%s) + TIMEOUT ))
until curl -fsS "$BASE/readyz" >/dev/null 2>&1; do
  if ! kill -0 "$SERVER_PID" 2>/dev/null; then echo "smoke: server exited early" >&2; exit 1; fi
  if (( $(date +%s) > deadline )); then echo "smoke: not ready after ${TIMEOUT}s" >&2; exit 1; fi
  sleep 2
done
echo "smoke: ready: $(curl -fsS "$BASE/readyz")"
for _ in 1 2 3 4; do  # new connections: any worker; /readyz said ready, so each must be
  curl -fsS "$BASE/healthz" | "$PYTHON" -c 'import json,sys; h=json.load(sys.stdin); w=h["worker"]; assert h["ready"] and h["serve_ready"] and h["maps_loaded"] > 0, h; print("smoke: worker", w["slot"], "of", w["workers"], "ready,", h["maps_loaded"], "map(s)")'
done

# A query that works on the demo site: the example /docs shows.
curl -fsS "$BASE/openapi.json" -o "$WORK/openapi.json"
"$PYTHON" - "$WORK/openapi.json" "$WORK/query.json" <<'PY'
import json, sys
spec = json.load(open(sys.argv[1]))
ex = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]["text_goal"]["value"]
json.dump(ex, open(sys.argv[2], "w"))
print("smoke: query", json.dumps(ex))
PY

curl -fsS -X POST "$BASE/v1/query" -H 'Content-Type: application/json' -H 'X-Request-ID: smoke-1' \
  --data @"$WORK/query.json" -o "$WORK/answer.json"
"$PYTHON" - "$WORK/answer.json" <<'PY'
import json, math, sys
d = json.load(open(sys.argv[1]))
g = d["goal"]
p, q = g["pose"]["position"], g["pose"]["orientation"]
assert all(math.isfinite(p[k]) for k in "xyz"), g
assert abs(math.sqrt(sum(q[k] ** 2 for k in "xyzw")) - 1) < 1e-5, g
assert isinstance(g["yaw"], float) and g["level_name"], g
assert len(d["coarse_path"]["node_ids"]) > 0 and len(d["coarse_path"]["waypoints"]) > 0, d["coarse_path"]
assert d["detail"] == "lean" and d["candidates"] is None and d["legs"] == [], "a lean one-level answer (0.2.0)"
assert len(d["fine_path"]["poses"]) > 0, d["fine_path"]
assert d["simulated"] is True
nav = d["nav_path"]  # nav_msgs/Path for Nav2: map frame, ends at the goal's base_link pose
assert nav["header"]["frame_id"] == "map" and nav["poses"] and nav["poses"][-1]["pose"] == g["pose"], nav["header"]
print(f"smoke: goal at ({p['x']:.2f}, {p['y']:.2f}, {p['z']:.2f}) yaw {g['yaw']:.2f} score {g['score']:.3f}; "
      f"coarse {len(d['coarse_path']['node_ids'])} nodes / {d['coarse_path']['length_m']:.1f} m; "
      f"fine {len(d['fine_path']['poses'])} poses; {d['timing_ms']['total']:.0f} ms")
PY

read -r code ctype < <(curl -sS -o "$WORK/problem.json" -w '%{http_code} %{content_type}\n' -X POST "$BASE/v1/query" \
  -H 'Content-Type: application/json' --data '{"site_id": "x", "goal": ')
if [[ "$code" != 4* || "$ctype" != application/problem+json* ]]; then
  echo "smoke: malformed query got $code $ctype, expected 4xx application/problem+json" >&2; exit 1
fi
"$PYTHON" -c 'import json,sys; d=json.load(open(sys.argv[1])); assert d["code"] and d["status"]==int(sys.argv[2]), d; print("smoke: malformed query ->", d["status"], d["code"])' \
  "$WORK/problem.json" "$code"

curl -fsS "$BASE/metrics" | grep -q 'lamp_queries_total{outcome="ok"}'
echo "smoke: OK"
