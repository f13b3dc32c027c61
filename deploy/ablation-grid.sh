#!/usr/bin/env bash
# The ablation grid of issue 15: loss (triplet | volume, log form) x hard positives (on | off) x
# pairwise negatives (on | off), each cell the demo's pipeline (deploy/demo.toml: the paper's
# window of fresh features, 1 refresher) with only those keys changed, trained from scratch for
# the same number of steps on one store, then evaluated (the trained row only; raw pixels and
# the untrained network do not depend on the cell: `quarry demo` on that world gives them).
#
#   deploy/ablation-grid.sh STORE OUT [STEPS] [CELL ...]
#     STORE  a validation world, e.g. runs/val/small (`quarry demo --seed 2 --dir runs/val`)
#     OUT    one directory per cell: OUT/<cell>/{spec.toml,launch/,eval/}
#     STEPS  training steps per cell [2000]
#     CELL   e.g. volume-hp-pn triplet-nohp-nopn [all eight]; a suffix -clutterP (e.g.
#            volume-hp-pn-clutter0.5) also sets [decoders] clutter = P, the weather-clutter share;
#            -fogP sets [decoders] fog = P, -fogPdD also fog_density = D (e.g. -fog0.5d3)
#   EVAL_SPLIT=val evaluates each cell on the store's validation split (500 queries) instead of
#   its test region: for choosing settings on a world whose test region is reported.
#   ARCH=small-relu trains that network instead of the demo's (the |·| layer's ablation).
#
# A fixed step count, not the demo's 15 minutes, so the cells see the same number of tuples
# whatever else the machine does, and a cell is comparable to a rerun. Cells already evaluated
# (OUT/<cell>/eval/eval.json) are skipped, so an interrupted grid resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
store=${1:?usage: deploy/ablation-grid.sh STORE OUT [STEPS] [CELL ...]}
out=${2:?usage: deploy/ablation-grid.sh STORE OUT [STEPS] [CELL ...]}
steps=${3:-2000}
shift $(( $# < 3 ? $# : 3 ))
cells=("$@")
case "${EVAL_SPLIT:-test}" in
  test) split_args=() ;;
  val) split_args=(--split val --max-queries 500) ;;
  *) echo "error: EVAL_SPLIT=$EVAL_SPLIT: use test or val" >&2; exit 2 ;;
esac
if [ ${#cells[@]} -eq 0 ]; then
  for loss in volume triplet; do for hp in hp nohp; do for pn in pn nopn; do cells+=("$loss-$hp-$pn"); done; done; done
fi
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/quarry/target}"
cargo build --release -q -p quarry
# A copy of the binary, so editing the sources while the grid runs cannot change a later cell.
mkdir -p "$out"
cp "$CARGO_TARGET_DIR/release/quarry" "$out/.quarry-$$"
export LD_LIBRARY_PATH="$PWD/.libtorch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
quarry() { "$out/.quarry-$$" "$@"; }
trap 'rm -f "$out/.quarry-$$"' EXIT
[ -f "$store/manifest.toml" ] || { echo "error: $store is not a store (build it with quarry demo --seed 2 --dir runs/val)" >&2; exit 2; }
for cell in "${cells[@]}"; do
  IFS=- read -r loss hp pn extra <<<"$cell"
  clutter=0.0 fog=0.0 density=1.0
  case "$extra" in
    "") ;;
    clutter[0-9]*) clutter=${extra#clutter} ;;
    fog[0-9]*d[0-9]*) fog=${extra#fog}; density=${fog#*d}; fog=${fog%d*} ;;
    fog[0-9]*) fog=${extra#fog} ;;
    *) echo "error: cell $cell: unknown suffix $extra (use -clutterP, -fogP or -fogPdD)" >&2; exit 2 ;;
  esac
  case "$loss/$hp/$pn" in
    volume/hp/pn|volume/hp/nopn|volume/nohp/pn|volume/nohp/nopn|triplet/hp/pn|triplet/hp/nopn|triplet/nohp/pn|triplet/nohp/nopn) ;;
    *) echo "error: cell $cell: use <volume|triplet>-<hp|nohp>-<pn|nopn>" >&2; exit 2 ;;
  esac
  dir="$out/$cell"
  if [ -f "$dir/eval/eval.json" ]; then echo "== $cell: evaluated already ($dir/eval/eval.json)"; continue; fi
  mkdir -p "$dir"
  sed -e "/^clutter = /d" -e "/^fog = /d" -e "/^fog_density = /d" -e "s|^store = .*|store = \"$store\"|" -e "s|^steps = .*|steps = $steps|" \
      -e "s|^hp = .*|hp = $([ "$hp" = hp ] && echo true || echo false)|" \
      -e "s|^pn = .*|pn = $([ "$pn" = pn ] && echo true || echo false)|" \
      -e "s|^loss = .*|loss = \"$loss\"|" -e "s|^max_minutes = .*|max_minutes = 60|" \
      -e "s|^arch = .*|arch = \"${ARCH:-small}\"|" \
      -e "s|^augment = .*|augment = 0.0\nclutter = $clutter\nfog = $fog\nfog_density = $density|" \
      deploy/demo.toml > "$dir/spec.toml"
  echo "== $cell: $steps steps ($(date -u +%H:%M:%S))"
  quarry launch "$dir/spec.toml" --run-id "grid-${cell//./_}" --log-dir "$dir/launch" --force --no-progress > "$dir/launch.log" 2>&1 \
    || { echo "error: $cell: the launch failed; see $dir/launch.log" >&2; tail -5 "$dir/launch.log" >&2; exit 1; }
  grep -E "^ *(steps|trainer)" "$dir/launch.log" | head -3 || true
  quarry eval --store "$store" --checkpoint "$dir/launch/checkpoints" --name "$cell" --no-raw-pixels --out "$dir/eval" "${split_args[@]}" > "$dir/eval.log" 2>&1 \
    || { echo "error: $cell: the evaluation failed; see $dir/eval.log" >&2; exit 1; }
  grep -E "^$cell" "$dir/eval.log" || tail -3 "$dir/eval.log"
done
