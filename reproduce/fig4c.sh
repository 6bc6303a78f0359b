#!/usr/bin/env bash
# Fig. 4b and 4c: MountainCar-v0 on the experiment's reservoir (sim: no feedback,
# noise; lab_configs/mountaincar_sim.yaml), seed 0, 300 episodes (Fig. 4b); then the
# readout weights of episode CHECKPOINT (default 180, the paper's) frozen and played
# for 200 episodes without learning (Fig. 4c, `labrl eval`).
# Then the same for seeds 0-9 (the paper shows one run): ten training runs, and
# each seed's weights of episode CHECKPOINT frozen for 200 episodes.
# Paper: 4b never reaches -110; 4c's average exceeds -110 at episode 141.
source "$(dirname "$0")/common.sh"
CHECKPOINT=${CHECKPOINT:-180}
labrl_allow_failures run lab_configs/mountaincar_sim.yaml --episodes "${EPISODES:-300}" --seed 0 \
    --out "$RESULTS/fig4b" --quiet
train=$(ls -d "$RESULTS"/fig4b/*-mountaincar-sim | tail -1)
"$LABRL" plot "$train" --title "Fig. 4b: MountainCar-v0, sim (no feedback), seed 0" \
    --out "$FIGURES/fig4b.png"
labrl_allow_failures eval "$train" --checkpoint "$CHECKPOINT" --episodes "${EVAL_EPISODES:-200}" \
    --out "$RESULTS/fig4c" --quiet
frozen=$(ls -d "$RESULTS"/fig4c/*-eval-ep"$CHECKPOINT" | tail -1)
"$LABRL" plot "$frozen" \
    --title "Fig. 4c: weights of episode $CHECKPOINT frozen, 200 episodes" \
    --out "$FIGURES/fig4c.png"
python reproduce/summarize.py "$train" "$frozen"

seeds=$RESULTS/fig4b-seeds
labrl_allow_failures sweep lab_configs/mountaincar_sim.yaml --trials "${TRIALS:-10}" \
    --episodes "${EPISODES:-300}" --set run.checkpoint_every="$CHECKPOINT" --out "$seeds" --quiet
frozen_seeds=()
for trial in "$seeds"/trials/*; do
    out=$RESULTS/fig4c-seeds/$(basename "$trial")
    labrl_allow_failures eval "$trial" --checkpoint "$CHECKPOINT" \
        --episodes "${EVAL_EPISODES:-200}" --out "$out" --quiet
    frozen_seeds+=("$(ls -d "$out"/*-eval-ep"$CHECKPOINT" | tail -1)")
done
python reproduce/summarize.py "$seeds" "${frozen_seeds[@]}"
