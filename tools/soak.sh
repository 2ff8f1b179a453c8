#!/usr/bin/env bash
# The soak of RELIABILITY.md: `dlo-servo run` for DURATION seconds (default 3600) with the
# paper-size random model on the simulated UR5e, its resident memory read from /proc once a
# minute. Run it on an otherwise idle machine: other load makes the worker fall behind, which
# the run then reports (and exits 3), as it should.
#
#   tools/soak.sh OUT_DIR [DURATION_S] [BINARY]
#
# Writes OUT_DIR/summary.txt (the run's stderr: its summary and warnings), OUT_DIR/status.jsonl
# (one status object a second), OUT_DIR/rss.csv (seconds since start, VmRSS in KiB, VmHWM in KiB)
# and OUT_DIR/run.rrd (the recording), and prints the RSS range and the run's exit code.
set -euo pipefail
out=${1:?usage: tools/soak.sh OUT_DIR [DURATION_S] [BINARY]}
duration=${2:-3600}
bin=${3:-target/release/dlo-servo}
[ -x "$bin" ] || { echo "no binary at $bin: build it first (cargo build --release)" >&2; exit 2; }
mkdir -p "$out"

"$bin" run --duration "$duration" --json-status --record "$out/run.rrd" \
  > "$out/status.jsonl" 2> "$out/summary.txt" &
pid=$!
start=$(date +%s)
# Sleeps up to $1 seconds, waking within a second of the run's end.
pause() {
  for _ in $(seq "$1"); do
    kill -0 "$pid" 2> /dev/null || return 0
    sleep 1
  done
}
echo "seconds,vm_rss_kib,vm_hwm_kib" > "$out/rss.csv"
# The first sample once the models are loaded (a sample at second 0 reads the bare process).
pause 10
while kill -0 "$pid" 2> /dev/null; do
  rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2> /dev/null || true)
  hwm=$(awk '/^VmHWM:/ {print $2}' "/proc/$pid/status" 2> /dev/null || true)
  [ -n "$rss" ] && echo "$(( $(date +%s) - start )),$rss,$hwm" >> "$out/rss.csv"
  pause 60
done
rc=0
wait "$pid" || rc=$?
awk -F, 'NR > 1 { n++; if (min == "" || $2 < min) min = $2; if ($2 > max) max = $2 }
  END { printf "RSS: %d samples, %.1f to %.1f MiB\n", n, min / 1024, max / 1024 }' "$out/rss.csv"
echo "exit code $rc"
exit "$rc"
