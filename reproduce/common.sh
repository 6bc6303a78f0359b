# Shared by the reproduce/fig*.sh scripts: paths, the labrl command, exit handling.
# RESULTS  where runs and sweeps go (default: results/, not committed)
# FIGURES  where the figures go (default: docs/figures/, committed)
# LABRL    the labrl command (default: labrl)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
RESULTS=${RESULTS:-results}
FIGURES=${FIGURES:-docs/figures}
LABRL=${LABRL:-labrl}
mkdir -p "$RESULTS" "$FIGURES"

# Run a labrl command; exit 1 (some trial failed or diverged) is a result to
# report, not a reason to stop before the figure. 2 (bad input) and 130 stop.
labrl_allow_failures() {
    local rc=0
    "$LABRL" "$@" || rc=$?
    if [ "$rc" -ne 0 ] && [ "$rc" -ne 1 ]; then
        echo "reproduce: '$LABRL $*' exited $rc" >&2
        exit "$rc"
    fi
    return 0
}
# TRIALS, EPISODES (and EVAL_EPISODES in fig4c.sh) override the paper's settings
# for a quick smoke run only; the defaults are the settings REPRODUCTION.md reports.
