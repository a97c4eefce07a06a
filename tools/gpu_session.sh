#!/usr/bin/env bash
# One GPU session: env benchmark, per-part and end-to-end training benchmarks, a short MemoNav run,
# and evaluation timing.
# Usage on the device:  OUT=/path bash tools/gpu_session.sh      (SMALL=1 for a CPU dry run)
# Each step has its own time limit (T_ENV, T_PIECES, T_PARTS, T_BENCH, T_BC, T_RUN, T_EVAL; 0 skips it)
# so the whole session fits one 10-minute command.  T_BC times the real BC stage of the job (bc/sps of
# metrics.jsonl after its first, compiling, window) at the config's sizes.
set -u
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
small=${SMALL:-0}
log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$OUT/timings.txt" >&2; }
python3 -c "import jax; print(jax.devices())" > "$OUT/timings.txt" 2>&1
if [ "$small" = 1 ]; then
  ENV_ARGS="--batch 8 --height 8 --width 32 --steps 2"
  TRAIN_CFG="configs/quick.yaml"; TRAIN_ARGS="--updates 1"; RUN_OVR="bc.updates=2 ppo.updates=2 pretrain.steps=2"
  EVAL_OVR="--limit 8 scenes.num_boxes=64"; T_ENV=${T_ENV:-300}; T_PARTS=${T_PARTS:-600}; T_PIECES=${T_PIECES:-300}
  PIECES_ARGS="--config configs/quick.yaml --panoramas 16 --envs 8 --repeats 1 --scenes 1"
  T_BENCH=${T_BENCH:-600}; T_RUN=${T_RUN:-900}; T_EVAL=${T_EVAL:-600}
  PARTS_ARGS="--config configs/quick.yaml --repeats 1 --scenes 1"; T_BC=${T_BC:-600}; BC_OVR="bc.updates=4 run.log_every=2"
else
  ENV_ARGS="--batch 4096 --steps 20"
  TRAIN_CFG="configs/memonav.yaml"; TRAIN_ARGS="--updates 3 agent.compute_dtype=bfloat16"
  RUN_OVR="agent.compute_dtype=bfloat16 pretrain.steps=300 bc.updates=120 ppo.updates=40 eval.every=0 run.log_every=5 run.checkpoint_every=20"
  EVAL_OVR=""; T_ENV=${T_ENV:-100}; T_PARTS=${T_PARTS:-0}; T_BENCH=${T_BENCH:-300}; T_RUN=${T_RUN:-0}
  T_PIECES=${T_PIECES:-120}; PIECES_ARGS="--config configs/memonav.yaml agent.compute_dtype=bfloat16"
  T_EVAL=${T_EVAL:-55}; PARTS_ARGS="--config configs/memonav.yaml --stages bc agent.compute_dtype=bfloat16"
  T_BC=${T_BC:-0}; BC_OVR="agent.compute_dtype=bfloat16 bc.updates=40 run.log_every=5 eval.every=0 run.time_limit_s=$((T_BC > 30 ? T_BC - 25 : 5))"
fi
step() { local limit=$1; shift; [ "$limit" = 0 ] && { log "$1 skipped"; return; }; log "$1"; shift
          timeout "$limit" "$@"; log "rc=$?"; }
step $T_ENV bench_env python3 tools/bench_env.py $ENV_ARGS > "$OUT/bench_env.jsonl" 2> "$OUT/bench_env.err"
step $T_PIECES bench_pieces python3 tools/bench_pieces.py $PIECES_ARGS > "$OUT/bench_pieces.jsonl" 2>> "$OUT/bench_env.err"
step $T_PARTS bench_parts python3 tools/bench_parts.py $PARTS_ARGS > "$OUT/bench_parts.jsonl" 2>> "$OUT/bench_env.err"
step $T_BENCH bench_train python3 tools/bench_train.py --config $TRAIN_CFG $TRAIN_ARGS > "$OUT/bench_train.jsonl" 2>> "$OUT/bench_env.err"
step $T_BC bc_rate python3 -m memonav_jax.train --config $TRAIN_CFG --run-dir /tmp/run_bc_rate --no-tensorboard \
    "run.stages=[bc]" $BC_OVR > "$OUT/bc_rate_log.txt" 2>&1
cp /tmp/run_bc_rate/metrics.jsonl "$OUT/bc_rate_metrics.jsonl" 2>/dev/null; rm -rf /tmp/run_bc_rate
[ -f "$OUT/bc_rate_log.txt" ] && { tail -c 3000 "$OUT/bc_rate_log.txt" | tr '\r' '\n' | tail -n 8 > "$OUT/bc_rate_tail.txt"; rm -f "$OUT/bc_rate_log.txt"; }
[ "$T_RUN" = 0 ] && exit 0
timeout $T_RUN python3 -m memonav_jax.train --config $TRAIN_CFG --run-dir /tmp/run_gpu --no-tensorboard $RUN_OVR > "$OUT/train_log.txt" 2>&1
log "train rc=$?"
cp /tmp/run_gpu/metrics.jsonl "$OUT/metrics.jsonl" 2>/dev/null
for set in val_1goal_hard val_4goal; do
  start=$(date +%s.%N)
  timeout $T_EVAL python3 -m memonav_jax.evaluate --checkpoint /tmp/run_gpu --episodes data/episodes/$set.json \
      --noise --out "$OUT/eval_$set.json" $EVAL_OVR >> "$OUT/train_log.txt" 2>&1
  rc=$?; end=$(date +%s.%N)
  log "evaluate $set rc=$rc seconds=$(python3 -c "print(round($end-$start,1))")"
done
tail -c 20000 "$OUT/train_log.txt" > "$OUT/train_tail.txt"; rm -f "$OUT/train_log.txt"
