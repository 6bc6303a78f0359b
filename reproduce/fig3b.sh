#!/usr/bin/env bash
# Fig. 3b: CartPole-v0 on the experiment's reservoir: no feedback (an extreme
# learning machine) with measurement noise, the `sim` backend of
# lab_configs/cartpole_sim.yaml (noise_std 0.02, 12 GHz detector, 8-bit ADC,
# mu 1.18, b 0.95 in model units = the experiment's 0.50, 0.40). Seeds 0-9, 300 episodes.
# Paper: reward 200 reached at episode 110 and kept to 300.
# With AWG_OSC=1, also one run (seed 0) through `awg-osc` against `labrl emulate`.
source "$(dirname "$0")/common.sh"
out=$RESULTS/fig3b
labrl_allow_failures sweep lab_configs/cartpole_sim.yaml --trials "${TRIALS:-10}" --episodes "${EPISODES:-300}" \
    --set run.checkpoint_every=50 --out "$out" --quiet
"$LABRL" plot "$out/trials/base-seed0" \
    --title "Fig. 3b: CartPole-v0, sim (no feedback, noise 0.02), seed 0" \
    --out "$FIGURES/fig3b.png"
python reproduce/summarize.py "$out"

if [ "${AWG_OSC:-0}" = "1" ]; then
    # The emulated instruments on loopback; their resource strings are printed first.
    log=$(mktemp)
    "$LABRL" emulate --host 127.0.0.1 --seed 0 >"$log" 2>/dev/null &
    emu=$!
    trap 'kill "$emu" 2>/dev/null || true' EXIT
    for _ in $(seq 100); do grep -q '^DPO72304SX:' "$log" && break; sleep 0.1; done
    awg=$(sed -n 's/^AWG70002A: *//p' "$log")
    scope=$(sed -n 's/^DPO72304SX: *//p' "$log")
    labrl_allow_failures run lab_configs/cartpole_awg_osc.yaml --episodes "${EPISODES:-300}" --seed 0 \
        --set "backend.awg_osc.awg.resource=$awg" --set "backend.awg_osc.scope.resource=$scope" \
        --set run.checkpoint_every=50 --out "$RESULTS/fig3b-awg-osc" --quiet
    run=$(ls -d "$RESULTS"/fig3b-awg-osc/*-cartpole-awg-osc | tail -1)
    "$LABRL" plot "$run" --title "Fig. 3b: CartPole-v0, awg-osc on the emulator, seed 0" \
        --out "$FIGURES/fig3b-awg-osc.png"
fi
