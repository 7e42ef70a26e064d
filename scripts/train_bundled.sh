#!/usr/bin/env bash
# Reproduce the bundled models models/<task>/ (checkpoint.json + safetensors + latent_prior.json,
# and planner.json where the task names planner settings; <= 10 MB per task):
#   1. generate demonstrations by trajectory optimisation (diffskill_ros.generate),
#   2. train VAE -> skills (policies + feasibility + reward) -> BC (diffskill_ros.train),
#   3. copy the run's checkpoint files into models/<task>/,
#   4. evaluate on the test split (diffskill_ros.evaluate) and keep the tables next to them.
#
# Usage: bash scripts/train_bundled.sh [TASK ...]      (default: LiftSpread GatherTransport CutRearrange)
# Knobs (environment): CONFIGS (demo configurations per task, default 200), WORKERS (generate
# processes, default 2), PRESET (fast|reference, default fast), ITERS (trajectory-optimiser
# iterations of every skill, default the preset's), EPOCHS (train epochs per stage,
# default: TrainConfig's), EVAL_CONFIGS (test configurations, default 20), THREADS (torch, default 1),
# VAE_THREADS (torch threads of the VAE stage, default THREADS), REWARD_RELABEL_P (share of reward
# samples with relabelled goals, default 0.5; 0 = the reference's), SKILL_ITERS (e.g.
# "rolling_pin=80": per-skill trajectory-optimiser iterations, default none), REUSE (dataset
# directories whose demos of the same jobs and settings are copied instead of recomputed),
# SKILL_BY_STAGE (train on one skill's demos per initial stage; default for CutRearrange the
# original's rule "uncut=knife cut=gripper one_moved=gripper", none for the other tasks),
# EXTRA_DEMOS (more demos of one skill on the stage it serves, after the first CONFIGS
# configurations: "SKILL:STAGE:N ...", e.g. "rolling_pin:board_sphere->flat_box:36
# spatula:spatula_sphere:24" makes the rolling pin's demos on the next 36 configurations from a
# sphere on the board to a flat goal and the spatula's on the next 24 that start on the spatula;
# with CONFIGS=0 a dataset holds only these), SKILL_ARGS (more `train --stage skills` flags;
# default for GatherTransport session 18's "--feas-after-reset-p 0.5 --n-cross-tool-neg 256",
# none for the other tasks), PLANNER_OBJECTIVE (product|log: written to the bundle's planner.json,
# which evaluate and planner_node follow; default log for GatherTransport and CutRearrange, none
# otherwise), VAE_BETA (the VAE's KL weight, `train --vae-beta`; default 0.02 for CutRearrange, whose
# VAE collapses at the reference's 1, docs/RESULTS.md session 20; 1 otherwise), LATENT_PRIOR
# (standard|data: planner.json's latent_prior, where the planner searches; default data for
# CutRearrange, none otherwise), PLANNER_RERANK (planner.json's rerank, `evaluate --rerank`: choose
# among each sequence's best M seeds at the latents of their decoded subgoals; default 10 for
# CutRearrange, docs/RESULTS.md session 23, none otherwise), REPEAT_LAST (planner.json's repeat_last,
# `evaluate --repeat-last`: more passes of the plan's last skill; default 8 for LiftSpread, whose pin
# flattens further with each, docs/RESULTS.md session 42, none otherwise), HALF (parts stored as float16 by
# `python -m diffskill_ros.models.export`; default "skills bc" for LiftSpread, whose run with 3-member
# policies is 14 MB in float32, none otherwise), LAST_SUBGOAL (planner.json's last_subgoal, `evaluate
# --last-subgoal`; default goal_decoded for LiftSpread's s44 recipe, none otherwise), LIFTSPREAD_RECIPE
# (s44, the default: s32, then the VAE's decoder retrained with its encoder frozen, `train.decoder`,
# on 50 lift-first spatula demos and 30 pin demos from where a spatula fine-tuned on them leaves the
# dough, and the last skill given G(E(goal)), docs/RESULTS.md sessions 44-45; s32: s29, then
# the pin's policy fine-tuned (FINETUNE_SEED, default 1) on POLICY_CHAINS (default 200) pin demos from where those models' own
# plan leaves the dough after the spatula (`generate --after-policy`, `train.finetune`, docs/RESULTS.md
# session 32); s29: the bundle's own demos of docs/RESULTS.md sessions 25-29, i.e. spatula demos,
# rolling-pin demos chained after them and on the board, the pin's at 80 iterations (SKILL_ITERS
# overrides) and smoothed at smooth_weight 0.3, and its training flags: a 60-epoch VAE, 3 policy
# members, planner-mined negatives, the log planner; CONFIGS and EXTRA_DEMOS then do not apply to
# LiftSpread; "generic": the steps every other task runs).
#
# CUTREARRANGE_RECIPE (s41, the default: the bundle of models/CutRearrange/README.md, i.e. 190 demos
# by stage plus 80 gripper policy chains from the session-37 bundle's plans (commit 97919df, taken
# with git archive, as is its VAE for the warm start), 3-member policies, and that bundle's knife
# policy grafted in (models.graft), ~4 h on 2 cores; s39: the same without the graft; "generic":
# the steps every other task runs, with CutRearrange's flags below and a fresh VAE).
# DRY_RUN=1 prints the s41/s39 recipe's commands instead of running them.
#
# Until the demo generator's datasets exist, the same pipeline runs on synthetic demos with
# SYNTHETIC=1 (what the tests do, tiny models): only for checking the plumbing, not for results.
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
TASKS=("${@:-LiftSpread GatherTransport CutRearrange}")
read -r -a TASKS <<< "${TASKS[*]}"
CONFIGS=${CONFIGS:-200}
WORKERS=${WORKERS:-2}
PRESET=${PRESET:-fast}
EVAL_CONFIGS=${EVAL_CONFIGS:-20}
THREADS=${THREADS:-1}
VAE_THREADS=${VAE_THREADS:-$THREADS}
REWARD_RELABEL_P=${REWARD_RELABEL_P:-0.5}
GEN_ARGS=()
[ -n "${ITERS:-}" ] && GEN_ARGS=(--iters "$ITERS")
[ -n "${SKILL_ITERS:-}" ] && read -r -a ITEMS <<< "$SKILL_ITERS" && GEN_ARGS+=(--skill-iters "${ITEMS[@]}")
[ -n "${REUSE:-}" ] && read -r -a DIRS <<< "$REUSE" && GEN_ARGS+=(--reuse "${DIRS[@]}")
EPOCH_ARGS=()
[ -n "${EPOCHS:-}" ] && EPOCH_ARGS=(--epochs "$EPOCHS")

# run CMD...: run it, or print it (shell-quoted) with DRY_RUN=1
run() {
  if [ "${DRY_RUN:-0}" = "1" ]; then printf '%q ' "$@"; echo; else "$@"; fi
}

# CutRearrange's s39 / s41 recipe (models/CutRearrange/README.md, docs/RESULTS.md sessions 37-41)
cutrearrange_bundle() {
  local recipe=$1
  local data="data/CutRearrange_cpu" run="runs/CutRearrange_bundled" s37
  s37=$(mktemp -d)
  run git archive 97919df models/CutRearrange -o "$s37/s37.tar"   # the session-37 bundle
  run tar -x -C "$s37" -f "$s37/s37.tar"
  local G=(python -m diffskill_ros.generate --task CutRearrange --split train --profile cpu --preset "$PRESET"
           --workers "$WORKERS" --no-progress)
  run "${G[@]}" --out "$data" --configs 40 --tools knife --stages uncut
  run "${G[@]}" --out "$data" --configs 90 --tools gripper --stages one_moved
  run "${G[@]}" --out "$data" --configs 60 --tools gripper --stages cut
  # the gripper's policy chains: from where the session-37 bundle's plan leaves the dough after its
  # knife (toward one piece moved) and after its first gripper skill (toward both moved)
  local C=("${G[@]}" --skill-opt gripper:side_restarts=1 --after-policy "$s37/models/CutRearrange")
  run "${C[@]}" --out "${data}_chains1" --configs 40 --stages uncut --tools gripper --after knife --goal-stage one_moved
  run "${C[@]}" --out "${data}_chains2" --configs 40 --stages cut --tools gripper --after gripper --goal-stage both_moved
  local T=(python -m diffskill_ros.train --data "$data" "${data}_chains1" "${data}_chains2" --out "$run"
           --threads "$THREADS" --no-progress --no-tensorboard
           --skill-by-stage uncut=knife cut=gripper one_moved=gripper)
  run "${T[@]}" --stage vae --vae-beta 0.02 --vae-init "$s37/models/CutRearrange" --vae-epochs 10
  run "${T[@]}" --stage skills --reward-relabel-p 0.5 --feas-after-reset-p 0.5 --n-cross-tool-neg 256 \
    --n-mined-neg 256 --policy-ensemble 3
  run "${T[@]}" --stage bc
  if [ "$recipe" = "s41" ]; then
    # s41: the session-37 bundle's knife (its cuts leave the gripper more to work with; session 41)
    run python -m diffskill_ros.models.graft --base "$run" --tool knife --donor "$s37/models/CutRearrange" \
      --out "${run}_graft"
    run="${run}_graft"
  fi
  run python -m diffskill_ros.models.export --run "$run" --out models/CutRearrange --half skills bc \
    --planner '{"objective": "log", "latent_prior": "data", "rerank": 10}'
  run python -m diffskill_ros.evaluate --task CutRearrange --method diffskill --configs "$EVAL_CONFIGS" \
    --models models/CutRearrange --out out/eval --threads "$THREADS"
  rm -rf "$s37"
}

for task in "${TASKS[@]}"; do
  cr_recipe=${CUTREARRANGE_RECIPE:-s41}
  if [ "$task" = "CutRearrange" ] && [ "${SYNTHETIC:-0}" != "1" ] && [ "$cr_recipe" = "s41" -o "$cr_recipe" = "s39" ]; then
    cutrearrange_bundle "$cr_recipe"
    continue
  fi
  [ "${DRY_RUN:-0}" = "1" ] && { echo "DRY_RUN applies to CutRearrange's s41/s39 recipes only" >&2; exit 2; }
  data="data/${task}_cpu"
  run="runs/${task}_bundled"
  # LiftSpread's own recipe (LIFTSPREAD_RECIPE=s29): its demos (step 1) and training flags (step 2)
  ls29=0
  ls32=0
  ls44=0
  recipe=${LIFTSPREAD_RECIPE:-s44}
  [ "$task" = "LiftSpread" ] && [ "${SYNTHETIC:-0}" != "1" ] && [ "$recipe" = "s29" -o "$recipe" = "s32" -o "$recipe" = "s44" ] && ls29=1
  [ "$ls29" = "1" ] && [ "$recipe" != "s29" ] && ls32=1
  [ "$ls29" = "1" ] && [ "$recipe" = "s44" ] && ls44=1
  if [ "${SYNTHETIC:-0}" = "1" ]; then
    data="data/${task}_synthetic"
    python - "$task" "$data" <<'PY'
import sys
from diffskill_ros.data import make_synthetic_dataset
from diffskill_ros.tasks import load_task
task = load_task(sys.argv[1])
make_synthetic_dataset(sys.argv[2], n_traj=40, T=10, tools=tuple(t.name for t in task.actuated_tools))
PY
  elif [ "$ls29" = "1" ]; then
    # 1. the s29 bundle's demos (docs/RESULTS.md sessions 25-29): the spatula from the task's starts,
    # the rolling pin chained after each spatula demo that reached NI 0.5 and from a sphere on the
    # board; the pin's trajectories smoothed (trajopt smooth_weight 0.3, session 28)
    # (GEN_ARGS repeats --skill-iters when SKILL_ITERS is set: the same values, so either one holds)
    read -r -a LS_ITERS <<< "${SKILL_ITERS:-rolling_pin=80}"
    G=(python -m diffskill_ros.generate --task LiftSpread --split train --profile cpu --preset "$PRESET"
       --skill-iters "${LS_ITERS[@]}" --skill-opt rolling_pin:smooth_weight=0.3 --workers "$WORKERS" --out "$data"
       --no-progress "${GEN_ARGS[@]}")
    S='spatula_sphere->flat_box'
    "${G[@]}" --configs 40 --tools spatula
    "${G[@]}" --configs 14 --start 40 --stages "$S" --tools spatula
    "${G[@]}" --configs 50 --start 112 --stages "$S" --tools spatula
    "${G[@]}" --configs 24 --stages "$S" --tools rolling_pin --after spatula --after-min-ni 0.5
    "${G[@]}" --configs 50 --start 112 --stages "$S" --tools rolling_pin --after spatula --after-min-ni 0.5
    "${G[@]}" --configs 40 --tools rolling_pin
  else
    # 1. demos: every single-tool skill of the task on CONFIGS training configurations
    if [ "$CONFIGS" != "0" ]; then
      python -m diffskill_ros.generate --task "$task" --configs "$CONFIGS" --split train \
        --profile cpu --preset "$PRESET" --workers "$WORKERS" --out "$data" --no-progress "${GEN_ARGS[@]}"
    fi
    # 1b. extra demos of one skill on the configurations of one stage (generate --stages)
    read -r -a EXTRA <<< "${EXTRA_DEMOS:-}"
    for item in "${EXTRA[@]}"; do
      IFS=: read -r skill stage n <<< "$item"
      python -m diffskill_ros.generate --task "$task" --configs "$n" --start "$CONFIGS" --stages "$stage" \
        --tools "$skill" --split train --profile cpu --preset "$PRESET" --workers "$WORKERS" --out "$data" \
        --no-progress "${GEN_ARGS[@]}"
    done
  fi
  # 2. training into one run directory: the VAE, then skills (policies, feasibility, reward), then BC.
  # Synthetic demos hold no particles, so no relabelled reward goals for them.
  relabel=$REWARD_RELABEL_P
  [ "${SYNTHETIC:-0}" = "1" ] && relabel=0
  # CutRearrange: the knife's demos from the uncut dough, the gripper's from the cut ones (the
  # original generated only those; the gripper squeezing uncut dough taught the planner to skip the cut)
  by_stage=${SKILL_BY_STAGE-}
  [ -z "${SKILL_BY_STAGE+x}" ] && [ "$task" = "CutRearrange" ] && [ "${SYNTHETIC:-0}" != "1" ] && \
    by_stage="uncut=knife cut=gripper one_moved=gripper"
  # GatherTransport (session 18): the gripper's demos from the scatter, the spatula's from the
  # gathered dough, feasibility endpoints after the tool reset, cross-tool negatives, the log planner
  gt=0
  [ "$task" = "GatherTransport" ] && [ "${SYNTHETIC:-0}" != "1" ] && gt=1
  # CutRearrange (session 21): session 18's recipe, a VAE at KL weight 0.02, the data latent prior;
  # session 23: planner-mined feasibility negatives and the rerank
  cr=0
  [ "$task" = "CutRearrange" ] && [ "${SYNTHETIC:-0}" != "1" ] && cr=1
  [ -z "${SKILL_BY_STAGE+x}" ] && [ "$gt" = "1" ] && by_stage="scatter=gripper gathered=spatula"
  skill_args=${SKILL_ARGS-}
  [ -z "${SKILL_ARGS+x}" ] && [ "$gt$cr" != "00" ] && skill_args="--feas-after-reset-p 0.5 --n-cross-tool-neg 256"
  [ -z "${SKILL_ARGS+x}" ] && [ "$cr" = "1" ] && skill_args="$skill_args --n-mined-neg 256"
  objective=${PLANNER_OBJECTIVE-}
  [ -z "${PLANNER_OBJECTIVE+x}" ] && [ "$gt$cr" != "00" ] && objective=log
  vae_beta=${VAE_BETA-}
  [ -z "${VAE_BETA+x}" ] && [ "$cr" = "1" ] && vae_beta=0.02
  latent_prior=${LATENT_PRIOR-}
  [ -z "${LATENT_PRIOR+x}" ] && [ "$cr" = "1" ] && latent_prior=data
  rerank=${PLANNER_RERANK-}
  [ -z "${PLANNER_RERANK+x}" ] && [ "$cr" = "1" ] && rerank=10
  [ -z "${SKILL_ARGS+x}" ] && [ "$ls29" = "1" ] && skill_args="--policy-ensemble 3 --n-mined-neg 256"
  [ -z "${PLANNER_OBJECTIVE+x}" ] && [ "$ls29" = "1" ] && objective=log
  repeat_last=${REPEAT_LAST-}
  [ -z "${REPEAT_LAST+x}" ] && [ "$task" = "LiftSpread" ] && repeat_last=8
  last_subgoal=${LAST_SUBGOAL-}
  [ -z "${LAST_SUBGOAL+x}" ] && [ "$ls44" = "1" ] && last_subgoal=goal_decoded
  half=${HALF-}
  [ -z "${HALF+x}" ] && [ "$task" = "LiftSpread" ] && half="skills bc"
  VAE_ARGS=()
  [ -n "$vae_beta" ] && VAE_ARGS=(--vae-beta "$vae_beta")
  [ "$ls29" = "1" ] && [ -z "${EPOCHS:-}" ] && VAE_ARGS+=(--vae-epochs 60)
  STAGE_ARGS=()
  [ -n "$by_stage" ] && read -r -a ITEMS <<< "$by_stage" && STAGE_ARGS=(--skill-by-stage "${ITEMS[@]}")
  SKILL_EXTRA=()
  [ -n "$skill_args" ] && read -r -a SKILL_EXTRA <<< "$skill_args"
  python -m diffskill_ros.train --data "$data" --out "$run" --stage vae --threads "$VAE_THREADS" \
    --no-progress --no-tensorboard "${EPOCH_ARGS[@]}" "${STAGE_ARGS[@]}" "${VAE_ARGS[@]}"
  python -m diffskill_ros.train --data "$data" --out "$run" --stage skills --threads "$THREADS" \
    --reward-relabel-p "$relabel" --no-progress --no-tensorboard "${EPOCH_ARGS[@]}" "${STAGE_ARGS[@]}" \
    "${SKILL_EXTRA[@]}"
  python -m diffskill_ros.train --data "$data" --out "$run" --stage bc --threads "$THREADS" \
    --no-progress --no-tensorboard "${EPOCH_ARGS[@]}" "${STAGE_ARGS[@]}"
  # 3. the bundled copy (diffskill_ros.models.export): weights (HALF parts as float16), checkpoint.json,
  # the latent prior, metrics for provenance, and planner.json with the settings named above. In the
  # s44 recipe the last skill's goal image goes only with the weights it was measured with (the
  # retrained decoder), so the s32 models the chains start from are session 43's, planner.json too
  planner_json() {
    python - "$objective" "$latent_prior" "$rerank" "$repeat_last" "${1:-}" <<'PY'
import json, sys
objective, prior, rerank, repeat_last, last_subgoal = sys.argv[1:]
settings = {k: v for k, v in (("objective", objective), ("latent_prior", prior), ("last_subgoal", last_subgoal)) if v}
for key, value in (("rerank", rerank), ("repeat_last", repeat_last)):
    if value:
        settings[key] = int(value)
print(json.dumps(settings))
PY
  }
  planner=$(planner_json "$([ "$ls44" = "1" ] || printf %s "$last_subgoal")")
  HALF_ARGS=()
  [ -n "$half" ] && read -r -a ITEMS <<< "$half" && HALF_ARGS=(--half "${ITEMS[@]}")
  python -m diffskill_ros.models.export --run "$run" --out "models/$task" --planner "$planner" "${HALF_ARGS[@]}"
  if [ "$ls32" = "1" ]; then
    # 3b. (s32) the pin's demos from where these models' plan leaves the dough after the spatula
    # (policy chains), the pin's policy fine-tuned on them (the rest kept), bundled in their place
    "${G[@]}" --out "${data}_chains" --configs "${POLICY_CHAINS:-200}" --stages "$S" --tools rolling_pin \
      --after spatula --after-policy "models/$task"
    python -m diffskill_ros.train.finetune --init "models/$task" --data "${data}_chains" --tools rolling_pin \
      --out "${run}_ft" --threads "$THREADS" --no-progress --seed "${FINETUNE_SEED:-1}"
    python -m diffskill_ros.models.export --run "${run}_ft" --out "models/$task" --planner "$planner" "${HALF_ARGS[@]}"
  fi
  if [ "$ls44" = "1" ]; then
    # 3c. (s44) the VAE's decoder retrained with its encoder frozen (the same latents, so the same
    # plans) on lift-first spatula demos and on pin demos from where a spatula fine-tuned on them
    # leaves the dough: images of the dough placed where the goals are, which the s29 demos lack
    python -m diffskill_ros.generate --task LiftSpread --split train --profile cpu --preset "$PRESET" \
      --workers "$WORKERS" --out "${data}_liftfirst" --configs 50 --stages "$S" --tools spatula \
      --skill-opt spatula:lift_restarts=2 --no-progress
    python -m diffskill_ros.train.finetune --init "models/$task" --data "${data}_liftfirst" --tools spatula \
      --out "${run}_sp" --threads 2 --seed 0 --no-progress
    "${G[@]}" --out "${data}_sp_chains" --configs 30 --stages "$S" --tools rolling_pin --after spatula \
      --after-policy "${run}_sp"
    python -m diffskill_ros.train.decoder --init "models/$task" --data "${data}_liftfirst" "${data}_sp_chains" \
      --out "${run}_dec" --threads 2 --no-progress
    python -m diffskill_ros.models.export --run "${run}_dec" --out "models/$task" --planner "$(planner_json "$last_subgoal")" \
      "${HALF_ARGS[@]}"
  fi
  du -sh "models/$task"
  # 4. evaluation on the fixed test split with the bundled models
  python -m diffskill_ros.evaluate --task "$task" --method diffskill --configs "$EVAL_CONFIGS" \
    --models "models/$task" --out "out/eval" --threads "$THREADS"
done
echo "tables: out/eval/table.md"
