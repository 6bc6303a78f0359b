#!/usr/bin/env bash
# Fig. 5b: MountainCar-v0 on the numerical model, max 100-episode average against
# the feedback strength kappa = 0, 0.1, ..., 1.5 for b = 0.9, 0.7, 0.5;
# 10 trials (seeds 0-9) of 1000 episodes per point: 480 trials.
# Paper: best near kappa = 1, worse above 1; b = 0.5 flat near -200.
# The full grid took 2.5 hours here (2 cores). KAPPA_GRID=0:1.5:0.3 (for example)
# runs part of it; every part goes into the same folder, and a sweep skips the
# trials done there, so the grid can be run in parts.
source "$(dirname "$0")/common.sh"
kappa_grid=${KAPPA_GRID:-0:1.5:0.1}
out=$RESULTS/fig5b
labrl_allow_failures sweep lab_configs/mountaincar_dde.yaml \
    --grid backend.dde.feedback_strength=$kappa_grid --grid reservoir.input_bias=0.9,0.7,0.5 \
    --trials "${TRIALS:-10}" --episodes "${EPISODES:-1000}" \
    --set run.checkpoint_every=100 --set run.state_interval_s=60 \
    --out "$out" ${WORKERS:+--workers "$WORKERS"} ${SCHEDULER:+--scheduler "$SCHEDULER"}
"$LABRL" sweep-plot "$out" --x backend.dde.feedback_strength --curve reservoir.input_bias \
    --title "Fig. 5b: MountainCar-v0, dde, 1000 episodes, ${TRIALS:-10} trials per point" --out "$FIGURES/fig5b.png"
python reproduce/summarize.py "$out"
