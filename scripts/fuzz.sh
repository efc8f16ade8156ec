#!/usr/bin/env bash
# Runs the property tests of tests/fuzz.rs (frame decoder and validation, gRPC messages, PLY
# and trajectory readers, MCAP session-log readers) for SECONDS, in rounds of CASES cases per
# property with a fresh random seed each round, and prints the totals. Exits non-zero on the
# first failure (proptest prints the minimal failing input).
# Usage: scripts/fuzz.sh SECONDS [CASES]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:?usage: scripts/fuzz.sh SECONDS [CASES]}"
cases="${2:-2000}"
properties=6
bin=$(cargo test --release --test fuzz --no-run --message-format=json 2>/dev/null |
    sed -n 's/.*"executable":"\([^"]*fuzz[^"]*\)".*/\1/p' | tail -1)
end=$((SECONDS + seconds))
rounds=0
while [ "$SECONDS" -lt "$end" ]; do
    if ! PROPTEST_CASES="$cases" "$bin" --quiet >/tmp/geogs-fuzz-round.log 2>&1; then
        cat /tmp/geogs-fuzz-round.log
        echo "fuzz: FAILED in round $((rounds + 1)) after $((rounds * cases * properties)) cases"
        exit 1
    fi
    rounds=$((rounds + 1))
done
echo "fuzz: ${SECONDS}s, $rounds rounds, $((rounds * cases * properties)) cases ($properties properties x $cases x $rounds), 0 failures"
