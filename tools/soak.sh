#!/usr/bin/env bash
# Soak test (not in CI): runs the stack for a long time and records, every few seconds, the
# resident memory (VmRSS) and the open file descriptors of each process, then checks that neither
# grew and that the logger lost nothing.
#     tools/soak.sh [DURATION_S=600] [INSTANCE=soak] [RUN_DIR=runs/soak]
# Writes RUN_DIR/soak.csv (t_s, process, pid, rss_kib, fds) beside the run's own files, prints the
# first and last minute of each process and a verdict; exit 1 on growth or loss. Build first:
# cargo build --release.
set -euo pipefail
cd "$(dirname "$0")/.."

DURATION=${1:-600}
INSTANCE=${2:-soak}
RUN_DIR=${3:-runs/soak}
INTERVAL=${SOAK_INTERVAL_S:-5}
# Growth allowed between the first and the last minute: RSS in KiB, descriptors in count.
RSS_SLACK_KIB=${SOAK_RSS_SLACK_KIB:-1024}
FD_SLACK=${SOAK_FD_SLACK:-0}

rm -rf "$RUN_DIR"
mkdir -p "$RUN_DIR"
./target/release/wmr-stack run --instance "$INSTANCE" --duration "$DURATION" --out "$RUN_DIR" \
  >"$RUN_DIR/stack.out" 2>"$RUN_DIR/stack.err" &
stack=$!
echo "t_s,process,pid,rss_kib,fds" >"$RUN_DIR/soak.csv"
start=$(date +%s)
while kill -0 "$stack" 2>/dev/null; do
  now=$(($(date +%s) - start))
  for process in wmr-stack wmr-plant wmr-controller wmr-logger; do
    for pid in $(pgrep -f "^[^ ]*$process .*--instance $INSTANCE( |$)" || true); do
      rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo "")
      fds=$(ls "/proc/$pid/fd" 2>/dev/null | wc -l)
      [ -n "$rss" ] && echo "$now,$process,$pid,$rss,$fds" >>"$RUN_DIR/soak.csv"
    done
  done
  sleep "$INTERVAL"
done
wait "$stack" || { echo "soak: wmr-stack failed, see $RUN_DIR/stack.err"; exit 1; }

python3 - "$RUN_DIR" "$DURATION" "$RSS_SLACK_KIB" "$FD_SLACK" <<'PY'
import csv, json, statistics, sys
run_dir, duration, rss_slack, fd_slack = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
rows = list(csv.DictReader(open(f"{run_dir}/soak.csv")))
ok = True
print(f"{'process':<16} {'rss first min':>14} {'rss last min':>13} {'fds first':>10} {'fds last':>9}")
for process in sorted({r["process"] for r in rows}):
    mine = [r for r in rows if r["process"] == process]
    # Skip the start-up: the first minute after 10 s, against the last minute.
    first = [r for r in mine if 10 <= float(r["t_s"]) < 70] or mine[:1]
    last = [r for r in mine if float(r["t_s"]) >= duration - 60] or mine[-1:]
    med = lambda rs, k: statistics.median(int(r[k]) for r in rs)
    rss0, rss1, fd0, fd1 = med(first, "rss_kib"), med(last, "rss_kib"), med(first, "fds"), med(last, "fds")
    grew = rss1 - rss0 > rss_slack or fd1 - fd0 > fd_slack
    ok &= not grew
    print(f"{process:<16} {rss0:>11.0f} KiB {rss1:>9.0f} KiB {fd0:>10.0f} {fd1:>9.0f}{'   GREW' if grew else ''}")
summary = json.load(open(f"{run_dir}/summary.json"))
for topic, c in summary["samples"].items():
    if c["lost"] != 0 or c["published"] != c["logged"]:
        ok = False
        print(f"logger lost samples on {topic}: {c}")
print(f"samples: " + ", ".join(f"{t} {c['logged']}/{c['published']}" for t, c in summary["samples"].items()))
print("soak: " + ("pass: no growth, nothing lost" if ok else "FAIL"))
sys.exit(0 if ok else 1)
PY
