#!/usr/bin/env bash
# The docs/ci.md job, end to end against a real `harvest serve` on a free loopback port.
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD
PY="${PYTHON:-python3}"
W=$(mktemp -d); export HARVEST_DATABASE_URL="sqlite:///$W/h.db" HARVEST_DATA_DIR="$W/data"
PORT=$($PY -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
$PY -m harvest_cli.main serve --port $PORT --workers 1 > $W/serve.log 2>&1 &
SERVE=$!
export HARVEST_URL=http://127.0.0.1:$PORT
for _ in $(seq 1 120); do curl -sf $HARVEST_URL/readyz >/dev/null && break; sleep 0.5; done
export HARVEST_TOKEN=$($PY -m harvest_cli.main apikey create --name ci)
# The docs/ci.md gate: the smooth policy passes it, its plain twin fails it.
GATE='{"max_degradation": 0.15, "min_completion_rate": 0.95}'
run() { local t0=$SECONDS; $PY -m harvest_cli.main remote evaluate --scenario preset:paper-4-targets \
  --policy policies/$1.safetensors --attack uniform pgd --epsilon 0.025 0.05 --episodes 100 --seed 0 \
  --gate "$GATE" --junit $W/$2.xml --out $W/$2.json > /dev/null 2> $W/$2.err; local rc=$?
  echo "$2: exit $rc in $((SECONDS - t0)) s; stderr: $(grep -v '^evaluate:' $W/$2.err | tr '\n' '|')"; }
run paper-4-targets-smooth pass
run paper-4-targets-smooth pass-again
run paper-4-targets fail
$PY -m harvest_cli.main evaluate --scenario preset:paper-4-targets --policy policies/paper-4-targets-smooth.safetensors \
  --attack uniform pgd --epsilon 0.025 0.05 --episodes 100 --seed 0 --gate "$GATE" --junit $W/local.xml --out $W/local.json --quiet > /dev/null; echo "local: exit $?"
cmp $W/pass.json $W/local.json && echo "remote report == local report (bytes)"
cmp $W/pass.xml $W/local.xml && echo "remote JUnit == local JUnit (bytes)"
grep -c "<testcase" $W/fail.xml; grep -c "<failure" $W/fail.xml
curl -s -o /dev/null -w "dashboard /ui/signin: %{http_code}\n" $HARVEST_URL/ui/signin
kill -TERM $SERVE; wait $SERVE; echo "serve exit $?"
rm -rf "$W"
