#!/usr/bin/env bash
# Soak test (not in CI): runs the stack for a long time under a CPU load and records, every few
# seconds, the resident memory (VmRSS) and the open file descriptors of each process, then checks
# that neither grew and that the logger lost nothing, and reports the loops' deadline misses by
# cause (own: the stack's; outside: the machine's, judged against the canaries).
#     tools/soak.sh [DURATION_S=600] [INSTANCE=soak] [RUN_DIR=runs/soak]
# The load: SOAK_LOAD=stress (default: stress-ng --cpu <CPUs> --cpu-load SOAK_LOAD_PERCENT=50, at
# SCHED_OTHER, where stress-ng is installed) or SOAK_LOAD=none. Own misses are reported, not
# failed on (SOAK_MAX_OWN_MISSES=N makes more than N a failure). SOAK_CONFIG=FILE runs that
# scenario file instead of the embedded default (config/examples/deploy-2cpu.toml: the
# documented deployment layout).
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

LOAD=${SOAK_LOAD:-stress}
LOAD_PERCENT=${SOAK_LOAD_PERCENT:-50}
MAX_OWN=${SOAK_MAX_OWN_MISSES:--1}

rm -rf "$RUN_DIR"
mkdir -p "$RUN_DIR"
load_pid=""
load_text="none"
if [ "$LOAD" = stress ]; then
  if command -v stress-ng >/dev/null; then
    stress-ng --cpu "$(nproc)" --cpu-load "$LOAD_PERCENT" --timeout "$((DURATION + 5))" \
      >"$RUN_DIR/stress.out" 2>&1 &
    load_pid=$!
    load_text="stress-ng --cpu $(nproc) --cpu-load $LOAD_PERCENT (SCHED_OTHER)"
  else
    echo "soak: stress-ng not installed (apt-get install stress-ng): running without a load"
  fi
fi
trap '[ -n "$load_pid" ] && kill "$load_pid" 2>/dev/null || true' EXIT
./target/release/wmr-stack run ${SOAK_CONFIG:+--config "$SOAK_CONFIG"} --instance "$INSTANCE" \
  --duration "$DURATION" --out "$RUN_DIR" --force \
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

python3 - "$RUN_DIR" "$DURATION" "$RSS_SLACK_KIB" "$FD_SLACK" "$MAX_OWN" "$load_text" <<'PY'
import csv, json, statistics, sys
run_dir, duration, rss_slack, fd_slack = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
max_own, load_text = int(sys.argv[5]), sys.argv[6]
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
print(f"load: {load_text}")
own_total = 0
for loop in ("plant", "controller"):
    m = summary["deadline_misses"].get(loop, {})
    late = summary.get("late_wakeups", {}).get(loop, {})
    own_total += m.get("own", 0)
    print(f"deadline misses {loop:<10} own {m.get('own', 0):>5}  outside {m.get('outside', 0):>5}  "
          f"unattributed {m.get('unattributed', 0):>5}   (of which >= 10 ms: own {late.get('own', 0)}, "
          f"outside {late.get('outside', 0)})")
for cpu, c in (summary.get("canary") or {}).get("cpus", {}).items():
    print(f"canary CPU {cpu}: {c['wakes']} wake-ups, {c['late_wakes']} >= 100 us late, "
          f"max {c['max_wakeup_latency_ns'] / 1e3:.0f} us, cost {100 * c['cpu_share']:.2f}% of the CPU")
h = summary["histograms"]
for name in ("plant.wakeup_latency", "controller.wakeup_latency", "canary.wakeup_latency"):
    if name in h:
        print(f"{name:<28} p50 {h[name]['p50_ns'] / 1e3:8.1f} us  p99 {h[name]['p99_ns'] / 1e3:8.1f} us  "
              f"p99.9 {h[name]['p999_ns'] / 1e3:8.1f} us  max {h[name]['max_ns'] / 1e3:9.1f} us")
if max_own >= 0 and own_total > max_own:
    ok = False
    print(f"{own_total} own deadline misses, more than SOAK_MAX_OWN_MISSES={max_own}")
print("soak: " + ("pass: no growth, nothing lost" if ok else "FAIL"))
sys.exit(0 if ok else 1)
PY
