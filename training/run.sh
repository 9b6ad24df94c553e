#!/usr/bin/env bash
# Train a campaign's model (RECIPE: default-model, the shipped one, or photo-finetune, issue 34's
# second campaign) in --stop-after segments, resumable on any machine.
#
# The resumable state (model, optimizer, scheduler, RNG, step) lives in training/$RECIPE/last.pt,
# which is committed: a fresh clone continues from it. The run itself writes to runs/$RECIPE/
# (not committed: periodic checkpoints); after each segment its last.pt and TensorBoard logs are
# copied back here. Usage, from the repository root, in the background:
#   RECIPE=photo-finetune nohup bash training/run.sh > runs/train.log 2>&1 &
# SEGMENT (steps per segment, default 500) and UNTIL (stop at this step, default: the recipe's end).
# NAME (default: RECIPE) names the run's folders (runs/$NAME, training/$NAME) and SETS adds --set
# overrides to a new run, for a fork of a recipe: NAME=backbone-finetune-lite0-resnet
# SETS="features=lite0+resnet" RECIPE=backbone-finetune bash training/run.sh (issue 51's follow-up).
# AMP (off | bf16 | auto) sets the precision a resumed run continues in; by default it keeps the
# one its checkpoint recorded (photo-finetune began in fp32: its state before step 270 records none,
# so pass AMP=off; in bf16 on an AVX512-BF16 CPU it diverged, see docs/amp.md). AMP=auto: bf16 where
# the CPU has it and its bf16 backward passes the trainer's probe (on the Zen 4 EPYC with the Conv3d
# layers on depth-2 volumes in fp32, which fixed that divergence's likeliest cause), fp32 elsewhere.
# photo-finetune reads its photographs from runs/photos, installed here on a new machine
# (training/install_photos.sh: the same Debian packages, the same sorted list, on every machine).
set -euo pipefail
cd "$(dirname "$0")/.."
RECIPE=${RECIPE:-default-model}
NAME=${NAME:-$RECIPE}
RUN=runs/$NAME
STATE=training/$NAME
SEGMENT=${SEGMENT:-500}
UNTIL=${UNTIL:-0}
mkdir -p "$RUN" "$STATE"
NEW=(--recipe "$RECIPE")
case "$RECIPE" in  # the recipes that mix photo pairs in
    photo-finetune|backbone-finetune|fast-model|fast-distill)
        [ -d runs/photos ] || bash training/install_photos.sh runs/photos
        NEW+=(--set photo_dir=runs/photos) ;;
esac
for kv in ${SETS:-}; do NEW+=(--set "$kv"); done

step_of() {  # the step stored in a checkpoint, 0 if there is none
    [ -f "$1" ] || { echo 0; return; }
    python -c "import sys; from stereorisk.nn.checkpoint import load_checkpoint; print(load_checkpoint(sys.argv[1])['step'])" "$1"
}

# A fresh machine (or a newer committed state): continue from the committed state.
if [ "$(step_of "$STATE/last.pt")" -gt "$(step_of "$RUN/last.pt")" ]; then
    cp "$STATE/last.pt" "$RUN/last.pt"
    [ -d "$STATE/tb" ] && cp -r "$STATE/tb" "$RUN/"
fi

while true; do
    step=$(step_of "$RUN/last.pt")
    total=$(python -c "import sys; from stereorisk.train.loop import get_recipe; print(get_recipe(sys.argv[1]).steps)" "$RECIPE")
    end=$total
    [ "$UNTIL" -gt 0 ] && [ "$UNTIL" -lt "$end" ] && end=$UNTIL
    [ "$step" -ge "$end" ] && break
    next=$(( (step / SEGMENT + 1) * SEGMENT ))
    [ "$next" -gt "$end" ] && next=$end
    if [ -f "$RUN/last.pt" ]; then
        stereorisk train --resume "$RUN/last.pt" --stop-after "$next" ${AMP:+--set "amp=$AMP"}
    else
        stereorisk train "${NEW[@]}" --out "$RUN" --stop-after "$next"
    fi
    cp "$RUN/last.pt" "$STATE/last.pt.tmp" && mv "$STATE/last.pt.tmp" "$STATE/last.pt"
    rm -rf "$STATE/tb.tmp" && cp -r "$RUN/tb" "$STATE/tb.tmp" && rm -rf "$STATE/tb" && mv "$STATE/tb.tmp" "$STATE/tb"
    echo "segment done: step $next, state in $STATE/last.pt ($(date -u +%FT%TZ))"
done
