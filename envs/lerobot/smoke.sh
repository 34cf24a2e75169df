#!/usr/bin/env bash
# The LeRobot peer path end to end, from a fresh state, in minutes (`make lerobot-smoke`, or
# `bash envs/lerobot/smoke.sh [OUT]` from the repository root once .venv and .venv-lerobot exist):
#   1. collect 4 scripted pick_place demonstrations at 32 px into a himem store   (main env)
#   2. export them as a LeRobot v3.0 dataset                                       (main env)
#   3. load and iterate it with LeRobot's own LeRobotDataset                        (peer env: check_dataset.py)
#   4. for each policy (ACT, Diffusion Policy): train a few steps with lerobot-train (peer env), check the served
#      adapter against the policy in-process (check_serving.py), serve the checkpoint (serve_policy.py) and evaluate
#      it on pick_place with `himem eval --policy ws://` (main env)
# A smoke test of the plumbing, not a benchmark: a policy trained 3 steps fails its episode at once. Timings and
# results go to OUT/summary.json. Overrides: PY (main python), LPY (peer python), POLICIES ("act diffusion"),
# STEPS (3), EPISODES (4).
set -euo pipefail

OUT=${1:-runs/lerobot-smoke}
PY=${PY:-.venv/bin/python}
LPY=${LPY:-.venv-lerobot/bin/python}
LBIN=$(dirname "$LPY")
POLICIES=${POLICIES:-act diffusion}
STEPS=${STEPS:-3}
EPISODES=${EPISODES:-4}
export MUJOCO_GL=${MUJOCO_GL:-egl} OMP_NUM_THREADS=1 HF_HUB_OFFLINE=1 WANDB_MODE=disabled

[ -x "$PY" ] || { echo "smoke: no main environment at $PY (make install EXTRAS=sim,flow,serve,lerobot)" >&2; exit 1; }
[ -x "$LPY" ] && [ -x "$LBIN/lerobot-train" ] || { echo "smoke: no LeRobot environment at $LPY (make env-lerobot)" >&2; exit 1; }
if [ -e "$OUT" ]; then
  [ -f "$OUT/.lerobot-smoke" ] || { echo "smoke: $OUT exists and is not an earlier smoke run; pick another OUT" >&2; exit 1; }
  rm -rf "$OUT"
fi
mkdir -p "$OUT"
touch "$OUT/.lerobot-smoke"
OUT=$(cd "$OUT" && pwd)
TIMES="$OUT/timings.tsv"
SERVER_PID=""
cleanup() { if [ -n "$SERVER_PID" ]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi; }
trap cleanup EXIT

elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
step() {  # step NAME LOG CMD...: run CMD, log to OUT/LOG, record its wall time
  local name=$1 log=$2; shift 2
  local t0 t1 rc=0
  echo "== $name" >&2
  t0=$(date +%s.%N)
  "$@" >"$OUT/$log" 2>&1 || rc=$?
  t1=$(date +%s.%N)
  printf '%s\t%s\t%s\n' "$name" "$(elapsed "$t0" "$t1")" "$rc" >>"$TIMES"
  if [ "$rc" != 0 ]; then echo "smoke: $name failed (rc $rc); the last lines of $OUT/$log:" >&2; tail -20 "$OUT/$log" >&2; exit "$rc"; fi
}

step collect collect.log "$PY" -m himem.cli.main collect --task pick_place --episodes "$EPISODES" --out "$OUT/store" \
  --image-size 32 --workers 1
# Every collected episode keeps its final observation with no action (action_mask False on the last step), so the
# export writes those frames with action 0 and the himem.action_mask feature (LeRobot's policies ignore the feature).
step export export.log "$PY" -m himem.cli.main export-lerobot "$OUT/store" --out "$OUT/lerobot" --no-progress
step check_dataset check_dataset.log "$LPY" envs/lerobot/check_dataset.py "$OUT/lerobot" --json "$OUT/check_dataset.json"

# Tiny configs: the plumbing, in seconds a step on 2 cores. Without ImageNet weights (no hub here); Diffusion
# Policy then needs GroupNorm (LeRobot's use_group_norm; BatchNorm fails on ResNet18's 1x1 feature map of a 32 px frame).
ACT_ARGS=(--policy.chunk_size=10 --policy.n_action_steps=10 --policy.dim_model=64 --policy.n_heads=2
  --policy.dim_feedforward=128 --policy.n_encoder_layers=1 --policy.n_decoder_layers=1 --policy.n_vae_encoder_layers=1
  --policy.latent_dim=8)
DP_ARGS=(--policy.use_group_norm=true --policy.horizon=16 --policy.n_action_steps=8 "--policy.down_dims=[32,64]"
  --policy.diffusion_step_embed_dim=32 --policy.spatial_softmax_num_keypoints=8 --policy.num_inference_steps=5
  --policy.scheduler_warmup_steps=0)

for policy in $POLICIES; do
  case $policy in
    act) args=("${ACT_ARGS[@]}") ;;
    diffusion) args=("${DP_ARGS[@]}") ;;
    *) echo "smoke: POLICIES: act and/or diffusion, got $policy" >&2; exit 2 ;;
  esac
  step "train_$policy" "train_$policy.log" "$LBIN/lerobot-train" --dataset.repo_id=local/x --dataset.root="$OUT/lerobot" \
    --dataset.video_backend=pyav --policy.type="$policy" --policy.device=cpu --policy.push_to_hub=false \
    --policy.pretrained_backbone_weights=null --wandb.enable=false --steps="$STEPS" --batch_size=2 --num_workers=0 \
    --log_freq=1 --save_freq="$STEPS" --output_dir="$OUT/train_$policy" "${args[@]}"
  ckpt="$OUT/train_$policy/checkpoints/last/pretrained_model"
  step "check_serving_$policy" "check_serving_$policy.log" "$LPY" envs/lerobot/check_serving.py --policy-dir "$ckpt" \
    --json "$OUT/check_serving_$policy.json"

  rm -f "$OUT/port_$policy"
  t0=$(date +%s.%N)
  "$LPY" envs/lerobot/serve_policy.py --policy-dir "$ckpt" --port 0 --port-file "$OUT/port_$policy" >"$OUT/serve_$policy.log" 2>&1 &
  SERVER_PID=$!
  for _ in $(seq 120); do [ -s "$OUT/port_$policy" ] && break; kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.5; done
  [ -s "$OUT/port_$policy" ] || { echo "smoke: serve_policy.py did not start; $OUT/serve_$policy.log:" >&2; tail -20 "$OUT/serve_$policy.log" >&2; exit 1; }
  printf '%s\t%s\t0\n' "serve_start_$policy" "$(elapsed "$t0" "$(date +%s.%N)")" >>"$TIMES"
  port=$(cat "$OUT/port_$policy")
  step "eval_$policy" "eval_$policy.log" "$PY" -m himem.cli.main eval --policy "ws://127.0.0.1:$port" --task pick_place \
    --episodes 1 --workers 1 --no-progress --out "$OUT/eval_$policy.json"
  cleanup
  SERVER_PID=""
done

"$PY" - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
times = {n: float(s) for n, s, _ in (line.split("\t") for line in (out / "timings.tsv").read_text().splitlines())}
chk = json.loads((out / "check_dataset.json").read_text())
summary = {"timings_s": times, "dataset": chk["meta"], "dataset_ok": chk["ok"], "policies": {}}
for p in sorted(out.glob("eval_*.json")):
    name = p.stem[len("eval_"):]
    ev = json.loads(p.read_text())
    srv = json.loads((out / f"check_serving_{name}.json").read_text())
    cfg = ev.get("policy_config") or {}
    summary["policies"][name] = {
        "params": cfg.get("params"), "train_steps": (cfg.get("train") or {}).get("steps"),
        "eval": {k: ev[k] for k in ("episodes", "success_rate", "ci95", "mean_length", "latency_ms", "failures")},
        "serving_check": {k: srv.get(k) for k in ("served_vs_in_process", "after_reset", "session_1_of_2", "session_2_of_2", "sessions", "latency_ms")},
    }
(out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
print(json.dumps(summary, indent=2))
EOF
echo "smoke: OK ($OUT)" >&2
