#!/usr/bin/env bash
# Service latency and throughput on the embedded sample (fast preset): one session streamed at
# RATE frames/s, then 4 concurrent sessions at RATE/2 each, each `geogs stream --json` summary
# (answered fps, latency p50/p95/p99 from when each frame was due, mapping lag, close time),
# and the ATE of every session's final trajectory next to `geogs run` on the same frames.
# usage: [OVERLOAD=skip-keyframes|block] [PRIOR=depth|reference] [SESSIONS=1|4|both]
#        scripts/bench_service.sh [FRAMES] [RATE] [BIN]
# (defaults skip-keyframes, depth, both, 60, 10, target/release/geogs built here; prints JSON
# lines; record them in BENCHMARKS.md with the machine). PRIOR=reference: monocular sessions
# on the evaluation-only reference prior of the sample (`geogs serve --reference-prior`), the
# ATE Sim(3)-aligned, next to `geogs run --prior reference`.
set -euo pipefail
cd "$(dirname "$0")/.."
n=${1:-60}
rate=${2:-10}
bin=${3:-}
if [ -z "$bin" ]; then
  cargo build --release -q
  bin=target/release/geogs
fi
tmp=$(mktemp -d)
trap 'kill $srv 2>/dev/null || true; rm -rf "$tmp"' EXIT
ref=tests/fixtures/icl_livingroom1_60/open3d_trajectory.tum
sample=tests/fixtures/icl_livingroom1_60
prior=${PRIOR:-depth}
case "$prior" in
  depth) align=se3 run_prior=() serve_prior=() stream_prior=() ;;
  reference) align=sim3 run_prior=(--prior reference) serve_prior=(--reference-prior "$sample")
    stream_prior=(--reference-prior) ;;
  *) echo "PRIOR must be depth or reference" >&2; exit 2 ;;
esac
ate() { # the ATE (RMSE, m; SE(3)- or, monocular, Sim(3)-aligned) of trajectory $1 against the sample's reference
  $bin eval ate --ref "$ref" --est "$1" --align "$align" --json 2>/dev/null |
    python3 -c 'import json,sys; print(json.load(sys.stdin)["rmse"])' 2>/dev/null || echo null
}
t0=$(date +%s.%N)
$bin run "$sample" --limit "$n" "${run_prior[@]}" --out "$tmp/run" --json >/dev/null 2>&1
echo "{\"run\": true, \"prior\": \"$prior\", \"wall_s\": $(echo "$(date +%s.%N) - $t0" | bc), \"ate_m\": $(ate "$tmp/run/trajectory.tum")}"
$bin serve --grpc 127.0.0.1:0 --data-dir "$tmp/sessions" "${serve_prior[@]}" >"$tmp/serve.out" 2>/dev/null &
srv=$!
for _ in $(seq 100); do grep -q "gRPC on" "$tmp/serve.out" && break; sleep 0.1; done
url="http://$(sed -n 's/.*gRPC on //p' "$tmp/serve.out")"
summary() { # the stream's summary line, with its session's ATE
  local s id
  s=$(tail -n 1 "$1")
  id=$(echo "$s" | python3 -c 'import json,sys; print(json.load(sys.stdin)["session_id"])')
  echo "$s" | python3 -c "import json,sys; d=json.load(sys.stdin); d['ate_m']=$(ate "$tmp/sessions/$id/trajectory.tum"); d.pop('log_path',None); print(json.dumps(d))"
}
overload=${OVERLOAD:-skip-keyframes}
sessions=${SESSIONS:-both}
if [ "$sessions" != 4 ]; then
  $bin stream "$sample" --limit "$n" --rate "$rate" --server "$url" --json --overload "$overload" \
    "${stream_prior[@]}" >"$tmp/one.jsonl"
  summary "$tmp/one.jsonl"
fi
[ "$sessions" = 1 ] && exit 0
pids=()
half=$(echo "$rate / 2" | bc -l)
for i in 1 2 3 4; do
  $bin stream "$sample" --limit "$n" --rate "$half" --server "$url" --json --overload "$overload" \
    "${stream_prior[@]}" >"$tmp/s$i.jsonl" &
  pids+=($!)
done
wait "${pids[@]}"
for i in 1 2 3 4; do summary "$tmp/s$i.jsonl"; done
