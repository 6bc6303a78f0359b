#!/usr/bin/env bash
# Fig. 5a: MountainCar-v0 on the numerical model, max 100-episode average against
# the input bias b = 0, 0.1, ..., 1.2, with (kappa 0.9) and without (kappa 0)
# delayed feedback; 10 trials (seeds 0-9) of 1000 episodes per point: 260 trials.
# Paper: near -200 for b <= 0.5, best near b = 1; -130.29 at b = 0.85 without feedback.
# Checkpoints every 100 episodes and the resumable state every 60 s keep the disk
# and the time spent writing small (per-episode checkpoints: ~1.2 GB for 260 trials).
# A killed run resumes: run this script again.
source "$(dirname "$0")/common.sh"
out=$RESULTS/fig5a
labrl_allow_failures sweep lab_configs/mountaincar_dde.yaml \
    --grid reservoir.input_bias=0:1.2:0.1 --grid backend.dde.feedback_strength=0.9,0 \
    --trials "${TRIALS:-10}" --episodes "${EPISODES:-1000}" \
    --set run.checkpoint_every=100 --set run.state_interval_s=60 \
    --out "$out" ${WORKERS:+--workers "$WORKERS"} ${SCHEDULER:+--scheduler "$SCHEDULER"}
"$LABRL" sweep-plot "$out" --x reservoir.input_bias --curve backend.dde.feedback_strength \
    --title "Fig. 5a: MountainCar-v0, dde, 1000 episodes" --out "$FIGURES/fig5a.png"
python reproduce/summarize.py "$out"
