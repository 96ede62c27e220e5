#!/usr/bin/env bash
# The paper's protocol end to end for one filter (Nimara et al., section 4.1, Tables 1-2, Figure 4):
#   1. SAC, 10 seeds                                  cftool train-sac    --filter F --seeds 0-9
#   2. Dreamer, 10 seeds of each decoder variant      cftool train-dreamer --filter F --seeds 0-9 --decoder-std learned|1.0|0.01
#   3. a 10 000-filter evaluation of every training run (cftool evaluate --run ID --n 10000)
#   4. the table and the curves                       cftool compare --filter F  (-> ./compare-F/)
#
# Usage:  examples/reproduce_paper.sh [6p2z|8p4z]        (default 6p2z; run from the folder that holds
#         the MLflow store, ./mlflow.db, or set MLFLOW_TRACKING_URI; every command reads it)
#
# Expected run time on the 2-core machine (everything runs one after another; a second job at the same
# time only halves the speed of both), from the measured speeds — SAC about 35 env steps/s on 6p2z,
# Dreamer 6p2z 32k steps in about 25 min a seed (22.7 min measured with a second training beside it), 8p4z 100k steps in about 5 h a seed, SAC 8p4z 1M
# steps in about 8 h a seed, one 10 000-filter evaluation 1-3 min; the fixed-sigma Dreamer variants
# are assumed as fast as the learned one (same networks):
#
#   6p2z (defaults: SAC 100k steps, Dreamer 32k steps)
#     SAC      10 seeds x 50 min            =   8.3 h
#     Dreamer  3 variants x 10 seeds x 25 min = 12.5 h
#     evaluate 40 runs x 1-3 min            =   0.7-2 h
#     total                                 about 21.5-23 h (0.9 days)
#   8p4z (defaults: SAC 1M steps, Dreamer 100k steps)
#     SAC      10 seeds x 8 h               =  80 h
#     Dreamer  3 variants x 10 seeds x 5 h  = 150 h
#     evaluate 40 runs x 1-3 min            =   0.7-2 h
#     total                                 about 231-232 h (9.6 days)
#
# Environment overrides (for a quick trial of the pipeline, not for the paper's numbers):
#   SEEDS=0-9      the training seeds          EVAL_N=10000   filters per final evaluation
#   STEPS=         total env steps of every training run (default: each trainer's default for F)
#   VARIANTS="learned 1.0 0.01"   the Dreamer decoder variants (--decoder-std values)
#
# Interrupted? A training stopped with Ctrl-C continues with `cftool train-sac --resume RUN` (the
# command prints it); then rerun this script with SEEDS set to the seeds still missing. Step 3 only
# evaluates training runs that have no evaluation on EVAL_N filters at their last checkpoint yet, so
# rerunning the script does not repeat finished evaluations.
set -euo pipefail

FILTER="${1:-6p2z}"
SEEDS="${SEEDS:-0-9}"
EVAL_N="${EVAL_N:-10000}"
STEPS="${STEPS:-}"
VARIANTS="${VARIANTS:-learned 1.0 0.01}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
CFTOOL="${CFTOOL:-cftool}"
if ! command -v "$CFTOOL" >/dev/null 2>&1; then
    if [[ -x "$HERE/../.venv/bin/cftool" ]]; then
        CFTOOL="$HERE/../.venv/bin/cftool"
    else
        echo "Error: cftool not found: activate the virtual environment or set CFTOOL=/path/to/cftool" >&2
        exit 2
    fi
fi
PYTHON="$(dirname "$(command -v "$CFTOOL")")/python"
[[ -x "$PYTHON" ]] || PYTHON=python3

case "$FILTER" in
    6p2z | 8p4z) ;;
    *) echo "Error: unknown filter '$FILTER': give 6p2z or 8p4z" >&2; exit 2 ;;
esac

steps_option=()
[[ -n "$STEPS" ]] && steps_option=(--steps "$STEPS")

stamp() { printf '\n=== %s  %s\n' "$(date '+%F %T')" "$*"; }

stamp "1/4 SAC on $FILTER, seeds $SEEDS"
"$CFTOOL" train-sac --filter "$FILTER" --seeds "$SEEDS" "${steps_option[@]}" --no-progress

for std in $VARIANTS; do
    stamp "2/4 Dreamer (decoder std $std) on $FILTER, seeds $SEEDS"
    "$CFTOOL" train-dreamer --filter "$FILTER" --seeds "$SEEDS" --decoder-std "$std" "${steps_option[@]}" --no-progress
done

stamp "3/4 evaluations on $EVAL_N filters"
# The finished training runs of the filter without a finished evaluation run on EVAL_N filters of
# their newest checkpoint (training runs tag it cftool.checkpoint_step, evaluation runs checkpoint_step).
pending="$("$PYTHON" - "$FILTER" "$EVAL_N" <<'PY'
import sys

from cftool import tracking


def step(value):
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


filter_name, n = sys.argv[1], int(sys.argv[2])
runs = tracking.list_runs(filter_name)
done = set()
for run in runs:
    tags = run.data.tags
    if tracking.run_kind(tags) == tracking.RUN_KIND_EVALUATION and run.info.status == "FINISHED":
        if run.data.metrics.get("eval/n", 0) >= n and tags.get(tracking.TRAINING_RUN_TAG):
            done.add((tags[tracking.TRAINING_RUN_TAG], step(tags.get("checkpoint_step"))))
for run in reversed(runs):  # oldest first
    tags = run.data.tags
    if tracking.run_kind(tags) != tracking.RUN_KIND_TRAINING or run.info.status != "FINISHED":
        continue
    if (run.info.run_id, step(tags.get("cftool.checkpoint_step"))) not in done:
        print(run.info.run_id)
PY
)"  # an assignment, so that set -e stops the script if listing the runs fails
RUNS=()
[[ -n "$pending" ]] && mapfile -t RUNS <<<"$pending"
echo "${#RUNS[@]} training run(s) to evaluate"
for run in "${RUNS[@]}"; do
    "$CFTOOL" evaluate --run "$run" --n "$EVAL_N" --no-progress
done

stamp "4/4 compare"
"$CFTOOL" compare --filter "$FILTER"
stamp "done: the table is in compare-$FILTER/summary.md, the curves in compare-$FILTER/curves.png"
