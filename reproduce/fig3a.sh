#!/usr/bin/env bash
# Fig. 3a: CartPole-v0 on the numerical model (dde, Eq. 5-6, kappa 0.9, mu 0.6),
# input bias b = 0.8 and b = 0, seeds 0-9, 300 episodes each.
# Paper: b = 0.8 solved at episode 130; b = 0 never reaches 200.
# Figure: the reward curves of seed 0 (not a chosen seed) for both biases.
source "$(dirname "$0")/common.sh"
out=$RESULTS/fig3a
labrl_allow_failures sweep lab_configs/cartpole_dde.yaml \
    --grid reservoir.input_bias=0.8,0 --trials "${TRIALS:-10}" --episodes "${EPISODES:-300}" \
    --set run.checkpoint_every=50 --out "$out" --quiet
"$LABRL" plot "$out/trials/input_bias=0.8-seed0" "$out/trials/input_bias=0-seed0" \
    --title "Fig. 3a: CartPole-v0, dde (kappa 0.9), seed 0" --out "$FIGURES/fig3a.png"
python reproduce/summarize.py "$out"
