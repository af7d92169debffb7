#!/usr/bin/env bash
# Runs every benchmark and writes its JSON into benchmarks/ (the README quotes these files).
# The store benchmark uses 512-d embeddings, so it runs on a Neo4j of its own (the vector index has one
# dimension per database); the others use the embedded default (NEO4J_URI, or the local instance).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks}
SSG=.venv/bin/ssg
mkdir -p "$OUT"
uri=$($SSG neo4j start --data var/bench-neo4j-512 --bolt-port 7697 2>/dev/null)
NEO4J_URI=$uri $SSG bench store --objects 10000 --dim 512 --json "$OUT/store.json"
$SSG neo4j stop --data var/bench-neo4j-512 >/dev/null
$SSG bench mapping --json "$OUT/mapping.json"
$SSG bench pipeline --json "$OUT/pipeline.json"
# MobileSAM (the checkpoint set-up fetched) beside the offline preset at both sizes, and its 512 input.
$SSG bench pipeline --preset mobilesam --preset offline --size 320x240 --size 640x480 --frames 4 --no-dbscan \
  --json "$OUT/pipeline_mobilesam.json"
$SSG bench pipeline --preset mobilesam --size 320x240 --frames 4 --no-dbscan --set segmenter.image_size=512 \
  --json "$OUT/pipeline_mobilesam_512.json"
# Text queries for the labelled objects of the real kitchen frames (world up is about -y there).
$SSG bench queries --source tum:../shared/data/redkitchen-b --labels tests/data/redkitchen_labels.json \
  --presets offline,mobilesam --up 0,-1,0 --json "$OUT/queries_redkitchen.json"
$SSG bench encoders --json "$OUT/encoders.json"
$SSG bench api --keep --json "$OUT/api.json"
# Perception alone against the pipelined worker; 8 writers against 1 under API load (it reuses bench-api-10000).
$SSG bench worker --preset offline --frames 16 --json "$OUT/worker.json"
$SSG bench fleet --writers 8 --frames 30 --json "$OUT/fleet.json"
$SSG bench history --json "$OUT/history.json"
# Association quality: five seeds at noise 0 and 1 (40 frames, 320x240), both presets, three refinement modes.
seqs=()
for seed in 11 13 17 19 23; do
  for noise in 0 1; do
    d=var/bench-seq/s${seed}n${noise}
    [ -f "$d/meta.json" ] || $SSG sim --out "$d" --seed $seed --frames 40 --width 320 --height 240 --noise $noise >/dev/null
    seqs+=(--quality "$d")
  done
done
$SSG bench mapping --sizes "" "${seqs[@]}" --presets oracle,offline --json "$OUT/mapping_quality.json"
