#!/usr/bin/env bash
# `make demo`: the main job end to end on a local store — synthetic logs → ingest → SQL →
# train a CPU-sized model → embeddings → retrieval report → serve. Sized for ~10 minutes on
# 2 cores after the build; a rerun reuses what is there (--resume). Override with DEMO_LOGS, DEMO_SECONDS, DEMO_EPOCHS, DEMO_ADDR,
# DEMO_DYN_EPOCHS (dynamics predictors), DEMO_SIMCLR_EPOCHS (the SimCLR baseline's state encoder),
# DEMO_SEG_EPOCHS and DEMO_SEG_IMAGES (freespace segmentation).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MCRL="$ROOT/target/release/mcrl"
DEMO="${DEMO_DIR:-$ROOT/demo}"
LOGS="${DEMO_LOGS:-10}"
SECONDS_PER_LOG="${DEMO_SECONDS:-120}"
EPOCHS="${DEMO_EPOCHS:-6}"
VISION="${DEMO_VISION:-swin-nano}"
ADDR="${DEMO_ADDR:-127.0.0.1:8080}"
DYN_EPOCHS="${DEMO_DYN_EPOCHS:-20}"
SIMCLR_EPOCHS="${DEMO_SIMCLR_EPOCHS:-3}"
SEG_EPOCHS="${DEMO_SEG_EPOCHS:-6}"
SEG_IMAGES="${DEMO_SEG_IMAGES:-120}"
STORE="$DEMO/store"

# Each step prints the time since the demo started, so a slow step shows where it is.
START=$(date +%s)
step() { printf '\n\033[1m== %s\033[0m  (%d s in)\n' "$*" "$(( $(date +%s) - START ))"; }

step "1/8 synthesise $LOGS drive logs of ${SECONDS_PER_LOG} s into $DEMO/logs"
"$MCRL" synth --out "$DEMO/logs" --logs "$LOGS" --seconds "$SECONDS_PER_LOG" --seed 7

step "2/8 ingest them into $STORE (a second run is a no-op)"
"$MCRL" ingest "$DEMO/logs" --store "$STORE"

step "3/8 explore with SQL"
"$MCRL" sql "SELECT split, count(*) AS triplets, round(avg(speed_mean), 2) AS speed, round(avg(accel_z_std), 3) AS accel_z_std FROM triplets GROUP BY split ORDER BY split" --store "$STORE"
"$MCRL" sql "SELECT triplet_id, round(accel_z_std, 3) AS roughness, round(speed_mean, 2) AS speed FROM triplets ORDER BY accel_z_std DESC LIMIT 5" --store "$STORE"

step "4/8 train MCRL4OR ($VISION, $EPOCHS epochs, CPU) and the mask-a baseline and write embeddings"
"$MCRL" train --store "$STORE" --model-id demo --vision "$VISION" --epochs "$EPOCHS" --batch-size 32 --warmup-epochs 2 --device auto --resume
"$MCRL" train --store "$STORE" --model-id demo-mask-a --vision "$VISION" --epochs "$EPOCHS" --batch-size 32 --warmup-epochs 2 --device auto --resume --mask-action

step "5/8 retrieval on the test split (SPEC §7, Table 1 style)"
"$MCRL" eval retrieval --store "$STORE" --model-id demo --baseline demo-mask-a

step "6/8 dynamics prediction (paper Task 2, Table 2): KBM, GRU from scratch, GRU + the frozen encoder of demo, GRU + a SimCLR-pretrained state encoder (the appendix's single-modal baseline)"
# Samples every 0.5 s (half of the default density) and 20 epochs keep this to a few minutes on 2 cores.
DYN=(--stride-s 0.5 --device auto --resume -q)
"$MCRL" dynamics train --store "$STORE" --model-id demo-kbm --predictor kbm "${DYN[@]}" > /dev/null
"$MCRL" dynamics train --store "$STORE" --model-id demo-gru --predictor gru --epochs "$DYN_EPOCHS" "${DYN[@]}" > /dev/null
"$MCRL" dynamics train --store "$STORE" --model-id demo-gru-mcrl --predictor gru --encoder demo --epochs "$DYN_EPOCHS" "${DYN[@]}" > /dev/null
# SimCLR pretrains the state encoder alone (the images are read, not used): a few epochs take well under a minute.
"$MCRL" train --store "$STORE" --model-id demo-simclr --objective simclr --vision "$VISION" --epochs "$SIMCLR_EPOCHS" --batch-size 32 --warmup-epochs 1 --device auto --resume
"$MCRL" dynamics train --store "$STORE" --model-id demo-gru-simclr --predictor gru --encoder demo-simclr --epochs "$DYN_EPOCHS" "${DYN[@]}" > /dev/null
"$MCRL" dynamics eval --store "$STORE" --model-id demo-gru-mcrl --baseline demo-gru-simclr,demo-gru,demo-kbm

step "7/8 freespace segmentation (paper Task 3, Table 3) on synthetic ORFD data: backbone from demo's vision encoder vs random"
# Small images and the tiny preset keep this to a few minutes on 2 cores; both runs see the same data and seed.
[ -d "$DEMO/orfd/training" ] || "$MCRL" synth --orfd "$DEMO/orfd" --orfd-images "$SEG_IMAGES" --orfd-size 256x144 --seed 7
SEG=(--data "$DEMO/orfd" --store "$STORE" --preset tiny --epochs "$SEG_EPOCHS" --device auto -q)
"$MCRL" segment train --model-id demo-seg-mcrl --init demo "${SEG[@]}"
"$MCRL" segment train --model-id demo-seg-random --init random --backbone "$VISION" "${SEG[@]}"
"$MCRL" segment eval --data "$DEMO/orfd" --store "$STORE" --model-id demo-seg-mcrl --baseline demo-seg-random -q

step "8/8 serve"
echo "page:    http://$ADDR/"
echo "example: curl -s http://$ADDR/v1/search/scenes -H 'content-type: application/json' -d '{\"triplet_id\": \"$("$MCRL" sql "SELECT triplet_id FROM triplets WHERE split = 'test' LIMIT 1" --store "$STORE" --format csv | tail -n1)\", \"k\": 5}'"
echo "dynamics: curl -s http://$ADDR/v1/dynamics/models; POST /v1/predict/trajectory with {\"model\": \"demo-gru-mcrl\", \"log_id\": ..., \"t_ns\": ...} (the page plots it)"
echo "(ctrl-c to stop)"
exec "$MCRL" serve --store "$STORE" --addr "$ADDR" --model demo
