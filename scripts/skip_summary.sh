#!/usr/bin/env bash
# One line after `make test`: what the suite skipped on this machine (see src/skips.rs), by
# reason, e.g. on a clone without ../shared beside it. Usage: skip_summary.sh SKIP_LOG
log="${1:?usage: skip_summary.sh SKIP_LOG}"
if [ ! -s "$log" ]; then
    echo "make test: nothing skipped"
    exit 0
fi
awk -F'\t' '
    { n++; r = $2
      if (r ~ /shared data|shared\/data|GEOGS_SHARED_DATA/) k = "no ../shared/data"
      else if (r ~ /GPU|adapter/) k = "no GPU adapter"
      else if (r ~ /venv|import|python|Python/) k = "no Python venv"
      else k = r
      c[k]++ }
    END { s = ""; for (k in c) s = s (s == "" ? "" : ", ") c[k] " for " k
          printf "make test: %d test%s skipped (%s); details: %s\n", n, (n == 1 ? "" : "s"), s, FILENAME }
' "$log"
