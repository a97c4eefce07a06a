#!/usr/bin/env bash
# The >= 10 M env-step MemoNav run (F_loc pretraining -> BC -> PPO) on one GPU, over two device
# calls: a warm device machine keeps /tmp between calls, so `resume` continues the same run from
# its last checkpoint with the compilation cache of `start`.
# Usage on the device:  OUT=/path bash tools/gpu_run.sh start|resume      (EVAL=1: evaluate after,
# on the datasets EVAL_SETS names, default "val_1goal_hard val_4goal").  Each call also returns
# $OUT/jaxcache.tgz; copied to .jaxcache/cache.tgz here and carried, it spares a cold machine the compiles.
# The defaults make 10.06 M env-steps: BC 380 updates × 256 clips × 100 steps (9.73 M) + PPO 5
# updates × 1024 envs × 64 steps (0.33 M); on an H100 BC runs at 12.6 k env-steps/s and PPO at 4.5 k
# (plus 167 s to compile its update), so BC carries most of the budget.  EXTRA="..." appends overrides; give `resume` the same
# EXTRA, except that the lengths of the current and later stages (bc.updates, ppo.updates) may change.
# The job checkpoints and stops by itself 40 s before T_TRAIN (run.time_limit_s), so a call loses no
# updates; in-loop validation is off (eval.every=0): EVAL=1 evaluates the final checkpoint instead.
set -u
phase=${1:?start or resume}
OUT=${OUT:-/tmp/gpu_out}; RUN=${RUN:-/tmp/run10m}; T_TRAIN=${T_TRAIN:-560}; T_EVAL=${T_EVAL:-80}
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache PYTHONUNBUFFERED=1
mkdir -p "$OUT"
# A cold machine loses /tmp/jaxcache: a carried .jaxcache/cache.tgz (the last call's $OUT/jaxcache.tgz)
# brings the compiled executables back, so only the run's state has to be rebuilt.
if [ ! -d /tmp/jaxcache ] && [ -f .jaxcache/cache.tgz ]; then tar -xzf .jaxcache/cache.tgz -C /tmp; fi
OVR="agent.compute_dtype=bfloat16 pretrain.steps=250 bc.updates=380 ppo.updates=5 ppo.minibatches=4 eval.every=0
     run.log_every=5 run.checkpoint_every=15 run.time_limit_s=$((T_TRAIN > 60 ? T_TRAIN - 40 : 20)) ${EXTRA:-}"
log() { echo "[$(date +%H:%M:%S)] $*" | tee -a "$OUT/timings_$phase.txt"; }
flag=""
if [ "$phase" = resume ]; then
  [ -d "$RUN/checkpoints" ] || { log "cold machine: no run in $RUN to resume"; exit 3; }
  flag="--resume"
fi
log "train $phase"
timeout "$T_TRAIN" python3 -m memonav_jax.train --config configs/memonav.yaml --run-dir "$RUN" --no-tensorboard \
    $flag $OVR > "$OUT/train_$phase.txt" 2>&1
train_rc=$?
log "train rc=$train_rc"
cp "$RUN/metrics.jsonl" "$RUN/config.yaml" "$OUT/" 2>/dev/null
if [ "${EVAL:-0}" = 1 ]; then
  for set in ${EVAL_SETS:-val_1goal_hard val_4goal}; do
    start=$(date +%s.%N)
    timeout "$T_EVAL" python3 -m memonav_jax.evaluate --checkpoint "$RUN" --episodes "data/episodes/$set.json" \
        --noise --out "$OUT/eval_$set.json" >> "$OUT/train_$phase.txt" 2>&1
    rc=$?; end=$(date +%s.%N)
    log "evaluate $set rc=$rc seconds=$(python3 -c "print(round($end-$start,1))")"
  done
fi
tail -c 12000 "$OUT/train_$phase.txt" | tr '\r' '\n' | grep -v '^\s*$' | tail -n 60 > "$OUT/tail_$phase.txt"
rm -f "$OUT/train_$phase.txt"
tar -czf /tmp/jaxcache.tgz -C /tmp jaxcache 2>/dev/null
[ "$(stat -c %s /tmp/jaxcache.tgz 2>/dev/null || echo 99999999)" -lt 16000000 ] && cp /tmp/jaxcache.tgz "$OUT/"
exit "$train_rc"  # the job's status, not that of the optional copy above
