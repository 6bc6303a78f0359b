#!/usr/bin/env bash
# Fig. 4a: MountainCar-v0 on the numerical model (dde, kappa 0.9, mu 0.6, b 0.8,
# alpha 1e-5, gamma 0.995), seeds 0-9, 300 episodes (the paper's solve is at 267).
# Paper: the 100-episode average exceeds -110 at episode 267.
# Figure: the reward curve of seed 0.
source "$(dirname "$0")/common.sh"
out=$RESULTS/fig4a
labrl_allow_failures sweep lab_configs/mountaincar_dde.yaml --trials "${TRIALS:-10}" --episodes "${EPISODES:-300}" \
    --set run.checkpoint_every=50 --out "$out" --quiet
"$LABRL" plot "$out/trials/base-seed0" \
    --title "Fig. 4a: MountainCar-v0, dde (kappa 0.9), seed 0" --out "$FIGURES/fig4a.png"
python reproduce/summarize.py "$out"
