#!/usr/bin/env bash
# Soak: SESSIONS concurrent clients stream the embedded sample (FRAMES frames each, fast
# preset, a small pipeline) into one `geogs serve` on loopback, session after session, for
# MINUTES. The server's RSS, open file descriptors and threads are sampled every 10 s; every
# finished session's trajectory is compared with the first one's (same frames, same pipeline:
# any difference beyond rounding would be cross-talk between sessions). Prints a CSV of the
# samples and one summary line (JSON); record it in BENCHMARKS.md.
# Usage: scripts/soak.sh SESSIONS MINUTES [FRAMES]
set -euo pipefail
cd "$(dirname "$0")/.."
sessions="${1:?usage: scripts/soak.sh SESSIONS MINUTES [FRAMES]}"
minutes="${2:?usage: scripts/soak.sh SESSIONS MINUTES [FRAMES]}"
frames="${3:-12}"
cargo build --release --quiet
bin=target/release/geogs
tmp=$(mktemp -d)
srv=
trap 'kill $srv 2>/dev/null || true; rm -rf "$tmp"' EXIT
cat >"$tmp/pipeline.json" <<JSON
{"keyframe_threshold_px": 20.0, "final_iterations": 10, "optim": {"iterations_per_keyframe": 8}}
JSON
$bin serve --grpc 127.0.0.1:0 --data-dir "$tmp/sessions" --pipeline-config "$tmp/pipeline.json" \
    --max-sessions $((sessions + 2)) >"$tmp/serve.out" 2>"$tmp/serve.err" &
srv=$!
for _ in $(seq 300); do grep -q "gRPC on" "$tmp/serve.out" && break; sleep 0.1; done
url="http://$(sed -n 's/.*gRPC on //p' "$tmp/serve.out")"
start=$SECONDS
end=$((start + minutes * 60))

client() {
    local i=$1 k=0
    while [ "$SECONDS" -lt "$end" ]; do
        k=$((k + 1))
        $bin stream --limit "$frames" --server "$url" --json --name "soak-$i-$k" \
            >>"$tmp/client$i.jsonl" 2>>"$tmp/client$i.err" || echo '{"error":true}' >>"$tmp/client$i.jsonl"
    done
}
pids=()
for i in $(seq "$sessions"); do
    client "$i" &
    pids+=($!)
done

echo "t_s,rss_kib,fds,threads"
samples="$tmp/samples.csv"
while [ "$SECONDS" -lt "$end" ]; do
    rss=$(awk '/^VmRSS/ {print $2}' "/proc/$srv/status")
    threads=$(awk '/^Threads/ {print $2}' "/proc/$srv/status")
    fds=$(ls "/proc/$srv/fd" | wc -l)
    echo "$((SECONDS - start)),$rss,$fds,$threads" | tee -a "$samples"
    sleep 10
done
wait "${pids[@]}"
rss=$(awk '/^VmRSS/ {print $2}' "/proc/$srv/status")
fds=$(ls "/proc/$srv/fd" | wc -l)
threads=$(awk '/^Threads/ {print $2}' "/proc/$srv/status")
echo "$((SECONDS - start)),$rss,$fds,$threads" | tee -a "$samples"

# Every session's trajectory against the first finished one.
python3 - "$tmp" "$samples" "$sessions" "$minutes" "$frames" <<'PY'
import glob, json, math, os, sys
tmp, samples, sessions, minutes, frames = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
runs, errors = [], 0
for f in sorted(glob.glob(os.path.join(tmp, "client*.jsonl"))):
    for line in open(f):
        r = json.loads(line)
        if "session_id" not in r and not r.get("error"):
            continue  # a per-frame line; the summary follows
        if r.get("error") or r.get("frames") != frames:
            errors += 1
        else:
            runs.append(r)
def poses(sid):
    p = os.path.join(tmp, "sessions", sid, "trajectory.tum")
    return [list(map(float, l.split())) for l in open(p) if l.strip() and not l.startswith("#")]
ref = poses(runs[0]["session_id"]) if runs else []
worst = 0.0
for r in runs[1:]:
    p = poses(r["session_id"])
    if len(p) != len(ref):
        worst = math.inf
        continue
    worst = max([worst] + [math.dist(a[1:4], b[1:4]) for a, b in zip(p, ref)])
rows = [list(map(int, l.split(","))) for l in open(samples)]
warm = [r for r in rows if r[0] >= 0.2 * minutes * 60] or rows
rss_warm, rss_end = warm[0][1], rows[-1][1]
print(json.dumps({
    "sessions": sessions, "minutes": minutes, "frames_per_session": frames,
    "sessions_finished": len(runs), "client_errors": errors,
    "rss_mib_after_warmup": round(rss_warm / 1024, 1), "rss_mib_end": round(rss_end / 1024, 1),
    "rss_mib_max": round(max(r[1] for r in rows) / 1024, 1),
    "rss_change_pct": round(100 * (rss_end - rss_warm) / rss_warm, 1),
    "fds_first_last": [rows[0][2], rows[-1][2]], "threads_first_last": [rows[0][3], rows[-1][3]],
    "worst_trajectory_difference_m": worst,
}))
PY
