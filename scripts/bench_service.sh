#!/usr/bin/env bash
# Service throughput: frames/s sustained through gRPC for 1 and 4 concurrent sessions on the
# embedded sample (fast preset), and `geogs run` on the same frames for the overhead.
# usage: scripts/bench_service.sh [FRAMES]   (prints JSON lines; record them in BENCHMARKS.md)
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-60}
cargo build --release -q
bin=target/release/geogs
tmp=$(mktemp -d)
trap 'kill $srv 2>/dev/null || true; rm -rf "$tmp"' EXIT
echo "# geogs run --limit $n"
$bin run --limit "$n" --out "$tmp/run" --json 2>/dev/null
$bin serve --grpc 127.0.0.1:0 --data-dir "$tmp/sessions" >"$tmp/serve.out" 2>/dev/null &
srv=$!
for _ in $(seq 100); do grep -q "gRPC on" "$tmp/serve.out" && break; sleep 0.1; done
url="http://$(sed -n 's/.*gRPC on //p' "$tmp/serve.out")"
echo "# 1 session through $url"
$bin stream --limit "$n" --server "$url" --json
echo "# 4 concurrent sessions"
pids=()
for i in 1 2 3 4; do
  $bin stream --limit "$n" --server "$url" --json >"$tmp/s$i.json" &
  pids+=($!)
done
wait "${pids[@]}"
cat "$tmp"/s?.json
