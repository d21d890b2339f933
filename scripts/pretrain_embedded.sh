#!/usr/bin/env bash
# How the shipped `embedded` checkpoint was made (its model card:
# src/gptdriver/checkpoints/embedded/README.md): a corpus of four simulated environments and NGSIM
# US-101 (and lighter highway traffic from stage 7 on), then eight training stages, each continuing the
# one before (--init-from), and the last stage's proposal blend. On the project's 2-core CPU the stages
# took about 450 minutes in all.
#
#   scripts/pretrain_embedded.sh                  # the full recipe, into pretrain/
#   SMOKE=1 scripts/pretrain_embedded.sh          # every command, tiny, in a few minutes: checks the recipe runs
#   SHIP=src/gptdriver/checkpoints/embedded scripts/pretrain_embedded.sh   # ... and install the result
#
# Settings (environment variables; each has a default):
#   OUT          where the corpus and the runs go                     (pretrain)
#   NGSIM        the NGSIM US-101 CommonRoad files; empty: leave them out   (../shared/data/ngsim/us101)
#   GPTDRIVER    the gptdriver command                                (gptdriver)
#   PROCS        processes of stage 3: 2 is torchrun, one thread each; 1 is one process   (2)
#   SCENES       every environment's scene count, instead of the recipe's
#   MAX_STEPS    cap on every stage's optimizer steps (the schedule is then that short)
#   MAX_MINUTES  cap on every stage's time limit
#   BLEND_FRAMES train frames the proposal blend is fitted on                     (3000)
#   SHIP         a directory to copy the last stage into as a checkpoint (config.json, metrics.json,
#                proposal_blend.json, model/, proposal/)
#   SMOKE=1      SCENES=2, MAX_STEPS=2, MAX_MINUTES=2, PROCS=1 (unless set), --size tiny, one NGSIM file
#
# Every command resumes when rerun after a kill (datasets are skipped once written, runs continue
# from their last checkpoint). Stages 1, 3 and 4 stopped at their time limits on the machine that
# made the checkpoint (1,281, 3,341 and 4,195 steps); on a faster one they run further.
set -euo pipefail

OUT=${OUT:-pretrain}
NGSIM=${NGSIM-../shared/data/ngsim/us101}
GPTDRIVER=${GPTDRIVER:-gptdriver}
SIZE=small
if [[ "${SMOKE:-0}" == 1 ]]; then
    SCENES=${SCENES:-2} MAX_STEPS=${MAX_STEPS:-2} MAX_MINUTES=${MAX_MINUTES:-2} PROCS=${PROCS:-1} SIZE=tiny
    BLEND_FRAMES=${BLEND_FRAMES:-16}
fi
PROCS=${PROCS:-2}

scenes() { echo "${SCENES:-$1}"; }                                     # the recipe's count, or SCENES
steps() { if [[ -n "${MAX_STEPS:-}" ]] && (( MAX_STEPS < $1 )); then echo "$MAX_STEPS"; else echo "$1"; fi; }
minutes() { if [[ -n "${MAX_MINUTES:-}" ]]; then echo "$MAX_MINUTES"; else echo "$1"; fi; }
gptdriver() { echo "+ gptdriver $*" >&2; command $GPTDRIVER "$@"; }  # the command, echoed

mkdir -p "$OUT"
cd "$OUT"

# The corpus: four simulated environments (seeds differ from the demo's 0-3) and NGSIM's train split.
simulate() {  # ENV SCENES SEED
    [[ -f "corpus/$1/manifest.json" ]] || gptdriver simulate --env "$1" --scenes "$(scenes "$2")" --seed "$3" --out "corpus/$1"
}
simulate highway      40  100
simulate merge        60  101
simulate roundabout   80  102
simulate intersection 120 103
parts=(corpus/highway corpus/merge corpus/roundabout corpus/intersection)
if [[ -n "$NGSIM" ]]; then
    case "$NGSIM" in /*) ngsim_dir=$NGSIM ;; *) ngsim_dir=$OLDPWD/$NGSIM ;; esac  # relative to where the script started
    ngsim_files=("$ngsim_dir")
    if [[ "${SMOKE:-0}" == 1 ]]; then
        scenarios=("$ngsim_dir"/*.xml*)
        ngsim_files=("${scenarios[0]}")  # one recording is enough to check the step runs
    fi
    [[ -f corpus/ngsim/manifest.json ]] || gptdriver import commonroad "${ngsim_files[@]}" --out corpus/ngsim
    parts+=(corpus/ngsim)
fi
[[ -f corpus/all/manifest.json ]] || gptdriver merge "${parts[@]}" --out corpus/all

# 1. From scratch, GPT-Driver's prompt, batch 8, two epochs' schedule; it stopped at its time limit
#    (1,281 steps in 44 minutes; it ran as two commands, the second resuming the first).
gptdriver train --data corpus/all --from-scratch --size "$SIZE" --out run1 --epochs 2 \
    ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --max-minutes "$(minutes 44)" --seed 0
# 2. The constant-velocity rollout added to the prompt (--motion-hint): 900 steps, one thread.
gptdriver train --data corpus/all --init-from run1 --motion-hint --out run2 --epochs 1 \
    --max-steps "$(steps 900)" --lr 1e-3 --threads 1
# 3. 3,400 steps of batch 16: two one-thread processes of batch 8 (3,341 steps at the 78-minute limit).
stage3=(train --data corpus/all --init-from run2 --out run3 --epochs 1 --max-steps "$(steps 3400)"
        --max-minutes "$(minutes 78)" --batch-size 8 --lr 1e-3 --threads 1)
if [[ "$PROCS" -gt 1 ]]; then
    echo "+ torchrun --nproc_per_node $PROCS gptdriver ${stage3[*]}" >&2
    torchrun --standalone --nproc_per_node "$PROCS" --no-python $GPTDRIVER "${stage3[@]}"
else
    gptdriver "${stage3[@]}"
fi
# 4. 5,000 steps of batch 8, one thread (4,195 steps at the 95-minute limit, beside another run).
gptdriver train --data corpus/all --init-from run3 --out run4 --epochs 10 --max-steps "$(steps 5000)" \
    --max-minutes "$(minutes 95)" --lr 1e-3 --threads 1 --seed 1
# 5. 3,600 steps of batch 8, one thread, the schedule run to its end (68 minutes).
gptdriver train --data corpus/all --init-from run4 --out run5 --epochs 10 --max-steps "$(steps 3600)" \
    --max-minutes "$(minutes 95)" --lr 1e-3 --threads 1 --seed 2

# 6. The learned proposal (a context MLP, out of fold on the train frames) in the prompt, where the
#    constant-velocity rollout was: 85 minutes of batch 8, one thread, the schedule fitted to the time
#    (4,408 steps beside another run): the checkpoint.
gptdriver train --data corpus/all --init-from run5 --out run6 --proposal context-mlp --no-motion-hint \
    --epochs 10 ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --max-minutes "$(minutes 85)" --fit-to-time --lr 1e-3 \
    --threads 1 --seed 3

# The light highway traffic of DiLu's setting (15 vehicles at density 2.0, seed 104): the highway
# above is dense, and there the ego seldom drove above 20 m/s.
[[ -f corpus/highway-sparse/manifest.json ]] || gptdriver simulate --env highway --vehicles 15 --density 2.0 \
    --scenes "$(scenes 40)" --seed 104 --out corpus/highway-sparse
[[ -f corpus/all-sparse/manifest.json ]] || gptdriver merge corpus/all corpus/highway-sparse --out corpus/all-sparse
# 7. Fine-tuned on that corpus (the fine-tuning rate, 3e-4), its proposal refitted on it: 50 minutes of
#    batch 8, one thread, the schedule fitted to the time (2,861 steps beside other work).
gptdriver train --data corpus/all-sparse --init-from run6 --out run7 --proposal context-mlp --no-motion-hint \
    --epochs 2 ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --max-minutes "$(minutes 50)" --fit-to-time --threads 1 --seed 3

# More light traffic (seed 105) and medium traffic (25 vehicles at density 1.5, seed 106): in DiLu's
# setting the seventh stage still drove 18.9 m/s where the IDM driver drove 21.1.
[[ -f corpus/highway-light2/manifest.json ]] || gptdriver simulate --env highway --vehicles 15 --density 2.0 \
    --scenes "$(scenes 60)" --seed 105 --out corpus/highway-light2
[[ -f corpus/highway-medium/manifest.json ]] || gptdriver simulate --env highway --vehicles 25 --density 1.5 \
    --scenes "$(scenes 40)" --seed 106 --out corpus/highway-medium
[[ -f corpus/all-light/manifest.json ]] || gptdriver merge corpus/all corpus/highway-sparse corpus/highway-light2 \
    corpus/highway-medium --out corpus/all-light
# 8. Fine-tuned on that corpus the same way, 45 minutes (2,577 steps beside other work): the checkpoint.
gptdriver train --data corpus/all-light --init-from run7 --out run8 --proposal context-mlp --no-motion-hint \
    --epochs 2 ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --max-minutes "$(minutes 45)" --fit-to-time --threads 1 --seed 3
# Its proposal blend by meta action, fitted on 3,000 of its train frames (written into run8).
gptdriver experiment proposal-blend --model run8 --data corpus/all-light --sample "${BLEND_FRAMES:-3000}" --out blend8
# Install run8 as a checkpoint: the weights, its proposal and blend, and the run's records, without
# checkpoints/ and logs/. Its config records the corpus by its name relative to OUT and the command
# that made it, never this machine's paths.
if [[ -n "${SHIP:-}" ]]; then
    case "$SHIP" in /*) ship=$SHIP ;; *) ship=$OLDPWD/$SHIP ;; esac
    mkdir -p "$ship"
    rm -rf "$ship/model" "$ship/proposal"
    cp -r run8/model "$ship/model"
    cp -r run8/proposal "$ship/proposal"
    rm -f "$ship/model/training_args.bin"  # the Trainer's pickle: not needed to load or fine-tune
    cp run8/metrics.json run8/proposal_blend.json "$ship/"
    python3 - run8/config.json "$ship/config.json" <<'PY'
import json, sys
source, target = sys.argv[1:]
config = json.load(open(source))
config["training"].update(data="corpus/all-light", init_from="run7", recipe="scripts/pretrain_embedded.sh (stage 8)")
with open(target, "w") as handle:
    json.dump(config, handle, indent=2)
    handle.write("\n")
PY
    echo "installed run8 into $ship" >&2
fi
echo "done: $OUT/run8" >&2
