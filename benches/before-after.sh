#!/usr/bin/env bash
# The #13 table, before and after, in one run on one machine: each row runs the same
# command with each railwim binary in turn, so that both see the same machine load.
#
#   benches/before-after.sh OLD_RAILWIM NEW_RAILWIM [rows]
#
# rows: any of simulate estimate calibrate (default: all). Passes are simulated once, with
# the first binary, into $WORK (default /tmp/railwim-before-after). Timings are wall times;
# `estimate` reports the estimator's own estimate_ms, the median of 5 runs. Each
# calibration's report (iterations, errors) is kept in $WORK/<pass>-<target dir>.log.
set -euo pipefail
old=$1 new=$2
shift 2
rows=${*:-simulate estimate calibrate}
here=$(cd "$(dirname "$0")/.." && pwd)
F=$here/fixtures
W=${WORK:-/tmp/railwim-before-after}
mkdir -p "$W"
cd "$W"

sim() { # out train layout speed [extra...]
  local out=$1 train=$2 layout=$3 speed=$4
  shift 4
  [ -f "$out" ] || "$old" simulate --train "$F/trains/$train.toml" --layout "$F/layouts/$layout.toml" \
    --speed "$speed" --cutoff 20 --out "$out" "$@" >/dev/null
}
seconds() { # log command...: wall time of the command, its output into log
  local log=$1 t0 t1
  shift
  t0=$(date +%s.%N)
  "$@" >"$log" 2>&1 || echo "  (failed: $*, see $log)" >&2
  t1=$(date +%s.%N)
  echo "$t1 - $t0" | bc
}
tag() { basename "$(dirname "$(dirname "$1")")"; } # the target dir a binary was built in
median_ms() { # bin pass
  for _ in 1 2 3 4 5; do
    "$1" estimate --cutoff 20 --json "$2" | python3 -c 'import json,sys; print(json.load(sys.stdin)["estimate_ms"])'
  done | sort -g | sed -n 3p
}
row() { printf '| %s | %s | %s |\n' "$1" "$2" "$3"; }

echo "| what | before | after |"
echo "|---|---|---|"
for r in $rows; do
  case $r in
  simulate)
    t=()
    for b in "$old" "$new"; do
      t+=("$(seconds "sim-$(tag "$b").log" "$b" simulate --train "$F/trains/benchmark.toml" \
        --layout "$F/layouts/two-point.toml" --speed 4.2778 --out "sim-$(tag "$b").mcap")")
    done
    row "simulate, benchmark train, 15.4 km/h, 2 points (s)" "${t[0]}" "${t[1]}"
    ;;
  estimate)
    sim p12-9.mcap benchmark nine-point 20 --noise
    sim p12-2.mcap benchmark two-point 20 --noise
    sim p134-9.mcap freight-32 nine-point 20 --noise
    sim p12-9-10k.mcap benchmark nine-point 20 --noise --rate 10000
    for p in p12-9 p12-2 p134-9 p12-9-10k; do
      row "estimate $p (estimate_ms, median of 5)" "$(median_ms "$old" $p.mcap)" "$(median_ms "$new" $p.mcap)"
    done
    ;;
  calibrate)
    sim c12-9.mcap benchmark nine-point 25
    sim c12-9-noise.mcap benchmark nine-point 25 --noise
    cat > known.toml <<'TOML'
name = "benchmark train, static loads (Table 3)"
axles = [
  { left_kn = 86.655, right_kn = 86.655 }, { left_kn = 86.655, right_kn = 86.655 },
  { left_kn = 86.655, right_kn = 86.655 }, { left_kn = 86.655, right_kn = 86.655 },
  { left_kn = 86.655, right_kn = 86.655 }, { left_kn = 86.655, right_kn = 86.655 },
  { left_kn = 39.24, right_kn = 39.24 }, { left_kn = 39.24, right_kn = 39.24 },
  { left_kn = 38.01375, right_kn = 38.01375 }, { left_kn = 38.01375, right_kn = 38.01375 },
  { left_kn = 38.01375, right_kn = 38.01375 }, { left_kn = 38.01375, right_kn = 38.01375 },
]
TOML
    { echo "[layout]"; echo "detector_position = 55.0"; echo "sample_rate_hz = 1000.0"
      for k in 1 2 3 4 5 6 7 8 9; do
        printf '[[layout.points]]\nid = "m%s"\nposition = %s\n' $k "$(echo "59.7 + 0.6 * $k" | bc)"
      done; } > nine-point.toml
    for p in c12-9 c12-9-noise; do
      t=()
      for b in "$old" "$new"; do
        t+=("$(seconds "$p-$(tag "$b").log" "$b" calibrate --config nine-point.toml --pass $p.mcap \
          --loads known.toml --out "$p-$(tag "$b").toml")")
      done
      row "calibrate $p (s; iterations and errors in $W/$p-*.log)" "${t[0]}" "${t[1]}"
    done
    ;;
  esac
done
