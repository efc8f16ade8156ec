#!/usr/bin/env bash
# The time of each test binary of a `cargo test` run and the total, from its output (cargo
# prints "Running NAME" before a binary and "finished in S" after it). Usage:
# test_times.sh CARGO_TEST_LOG [BUILD_SECONDS]
log="${1:?usage: test_times.sh CARGO_TEST_LOG [BUILD_SECONDS]}"
awk -v build="${2:-}" '
    /^ *Running / { name = $2; if ($2 == "unittests") name = $3 }
    /^ *Doc-tests / { name = "doc-tests " $2 }
    /^test result:/ {
        if (match($0, /finished in [0-9.]+s/)) {
            s = substr($0, RSTART + 12, RLENGTH - 13) + 0
            t[++n] = name; secs[n] = s; total += s
        }
    }
    END {
        printf "make test: time per test binary (s)\n"
        for (i = 1; i <= n; i++) printf "  %8.1f  %s\n", secs[i], t[i]
        printf "  %8.1f  total in tests", total
        if (build != "") printf "; build %d s", build
        printf "\n"
    }
' "$log"
