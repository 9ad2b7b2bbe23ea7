#!/bin/bash
# The job script of `benchmark.sh --slurm`: one task of the job array runs one run of the sweep.
#
# To adapt it to your cluster, copy it, edit the copy and pass it with --template FILE:
# add #SBATCH lines (they are the defaults; benchmark.sh's --partition, --time, --cpus-per-task,
# --gpus, --account, --mem, --qos and --sbatch-args go on the sbatch command line, which wins), and
# the set-up your nodes need before the last line (module load, activating an environment).
#
# benchmark.sh gives this script the task's command as its arguments:
#     PYTHON bench/sweep/sweep.py --slurm-task MANIFEST
# which runs run number $SLURM_ARRAY_TASK_ID of MANIFEST with --resume, unless it has finished;
# benchmark.sh --tune --slurm: PYTHON bench/tuning/tune.py --worker DIR/tune.json, a worker that pulls trials
# from the studies until each has its budget.
#
#SBATCH --job-name=distrl-bench
#SBATCH --requeue
#SBATCH --open-mode=append
# --requeue: a task whose node fails or that is preempted goes back into the queue, and resumes from
# its run's checkpoint when it starts again. --open-mode=append: its log is appended to, not reset.

# module load python/3.11
# source "$HOME/distributional-rl/.venv/bin/activate"

exec "$@"
