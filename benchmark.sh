#!/bin/bash
# Seed sweeps of the algos/ scripts, on this machine or a SLURM cluster, and the paper's figures.
#
#   ./benchmark.sh                       the paper's sweep: 6 algorithms x 3 environments x N in {7, 51, 100}
#                                        x 10 seeds, and the 2 expected-value baselines once per env and
#                                        seed (600 runs), 1e6 steps, 5 evaluation episodes every 1000 steps
#   ./benchmark.sh --algos "sac_qr sac_fqf" --envs HopperBulletEnv-v0 --n-quantiles "7 51" --seeds 3
#   ./benchmark.sh --jobs 4 -- --hidden-dim 64      4 runs at a time; flags after -- go to every script
#   ./benchmark.sh --dry-run ...         print one command per run, run nothing
#   ./benchmark.sh --slurm --partition gpu --time 24:00:00 --cpus-per-task 4 --gpus 1 ...
#                                        submit the sweep as one SLURM job array
#   ./benchmark.sh --plot runs/benchmark figures and tables of a sweep (in runs/benchmark/plots/;
#                                        several folders: drawn together)
#   ./benchmark.sh --speed [args]        steps/s of every script (bench/speed/speed.py)
#   ./benchmark.sh --tune [args]         optuna studies as the paper tuned (bench/tuning/tune.py; --tune --help)
#   ./benchmark.sh --help                every flag
#
# Finished runs (with summary.json) are never redone; unfinished ones resume from their checkpoint:
# after an interruption, run the same command again. The work is done by bench/*.py.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)

# The interpreter: $PYTHON, else the project's virtual environment, else python3.
if [[ -z ${PYTHON:-} ]]; then
    if [[ -x $here/.venv/bin/python ]]; then PYTHON=$here/.venv/bin/python; else PYTHON=python3; fi
fi

case "${1:-}" in
    --plot)  shift; exec "$PYTHON" "$here/bench/plots/plot.py" "$@" ;;
    --speed) shift; exec "$PYTHON" "$here/bench/speed/speed.py" "$@" ;;
    --tune)  shift; exec "$PYTHON" "$here/bench/tuning/tune.py" "$@" ;;
    *)       exec "$PYTHON" "$here/bench/sweep/sweep.py" "$@" ;;
esac
