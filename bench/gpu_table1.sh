#!/usr/bin/env bash
# docs/TABLE1.md on the GPU, a group of cells per device call (each under 10 minutes):
#   bash bench/gpu_table1.sh state state-sparse state+demos state-sparse+demos
#   PARALLEL=4 bash bench/gpu_table1.sh curl curl+demos image image+demos
#   bash bench/gpu_table1.sh boxes boxes+demos pixel pixel+demos   # trains the shared detector first
# Carry .whl and runs/table1: the cells finished by earlier calls, and their shared detector.
# Each call's $OUT/table1.tgz holds every cell's small files (result.json once finished,
# command.txt, train.log, run/metrics.csv; never checkpoints), rewritten every 20 s, so a call cut
# short keeps the cells it finished and the curves of those it did not; $OUT/detector.tgz holds the
# trained detector. Unpack both here (`tar -xzf /work/.device/N/table1.tgz`, the same for
# detector.tgz) before the next call, and `python -m mjx_reach.table1 --report-only` rewrites the
# table from them. A cell cut short resumes from its checkpoint while the machine stays warm (its
# checkpoints stay there); on a fresh machine it starts over. The device returns at most 8 files.
# The committed cells count as finished too: `mkdir -p runs/table1 && cp -r docs/data/table1/*
# runs/table1/` before the first call of a session.
source bench/gpu_setup.sh
set -o pipefail  # the table's exit status, not tee's
OUT_DIR=runs/table1

pack() {  # the cells' small files (an unfinished cell's curve so far too), and the table
  local files=()
  for cell in "$OUT_DIR"/*/; do
    cell=${cell%/}
    for f in result.json command.txt train.log run/metrics.csv; do
      [ -f "$cell/$f" ] && files+=("$cell/$f")
    done
  done
  [ ${#files[@]} -gt 0 ] || return 0
  tar -czf "$OUT/table1.tgz.part" "${files[@]}" && mv "$OUT/table1.tgz.part" "$OUT/table1.tgz"
  cp docs/TABLE1.md docs/table1.png "$OUT/" 2>/dev/null || true
  # Not inside table1.tgz: unpacked without its checkpoints, it would pass for a trained detector.
  cp "$OUT_DIR/detector/eval.json" "$OUT/detector_eval.json" 2>/dev/null || true
  # The whole trained detector (eval.json is written last), once: 0.3 MB.
  if [ -f "$OUT_DIR/detector/eval.json" ] && [ ! -f "$OUT/detector.tgz" ]; then
    tar -czf "$OUT/detector.tgz.part" "$OUT_DIR/detector" && mv "$OUT/detector.tgz.part" "$OUT/detector.tgz"
  fi
}

(while sleep 20; do pack; done) &
packer=$!
python3 -m mjx_reach.table1 --out "$OUT_DIR" --parallel "${PARALLEL:-4}" --cells "$@" 2>&1 \
  | tee -a "$OUT/table1.log"
status=$?
kill "$packer" 2>/dev/null
pack
exit $status
