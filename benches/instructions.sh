#!/usr/bin/env bash
# The estimator's instruction counts, which a loaded or shared machine does not blur as it
# does wall times: each binary's `railwim estimate` run once under callgrind on each pass,
# counting the instructions of the functions in src/estimate (the estimate itself; not the
# chain functions, made before its clock starts, nor reading the file, the bank, malloc).
#
#   benches/instructions.sh BANK PASS.mcap [PASS.mcap ...] -- RAILWIM [RAILWIM ...]
#
# e.g. after benches/before-after.sh (its passes in $WORK): build a bank with
#   railwim basis build --layout fixtures/layouts/nine-point.toml --speeds 18:22:5 --out bank9.bin
# Needs valgrind (apt-get install valgrind).
set -euo pipefail
usage() { echo "usage: $0 BANK PASS.mcap [PASS.mcap ...] -- RAILWIM [RAILWIM ...]" >&2; exit 2; }
[ $# -ge 4 ] || usage
command -v valgrind >/dev/null || { echo "valgrind is not installed" >&2; exit 1; }
bank=$1
shift
passes=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do passes+=("$1"); shift; done
[ $# -ge 2 ] && [ ${#passes[@]} -ge 1 ] || usage
shift
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
printf '| pass |'; for b in "$@"; do printf ' %s |' "$b"; done; echo
printf '|---|'; for _ in "$@"; do printf -- '---|'; done; echo
for p in "${passes[@]}"; do
  printf '| %s |' "$(basename "$p")"
  for b in "$@"; do
    if ! valgrind --tool=callgrind --callgrind-out-file="$out/cg" "$b" estimate --cutoff 20 \
      --bank "$bank" --json "$p" >/dev/null 2>"$out/err"; then
      printf ' failed: %s |' "$(grep -v '^==' "$out/err" | tail -1)"
      continue
    fi
    callgrind_annotate --auto=no --inclusive=no --threshold=100 "$out/cg" 2>/dev/null |
      { grep -E "src/estimate/" || true; } | { grep -v "BasisBank::load\|chain.rs" || true; } |
      awk '{gsub(",","",$1); s+=$1} END {printf " %.2fM |", s/1e6}'
  done
  echo
done
