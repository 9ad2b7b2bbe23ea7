"""The project's benchmarks: what runs the scripts of algos/ many times, and reads what they wrote.

    sweep/        seed sweeps, here or as a SLURM job array        (./benchmark.sh)
    tuning/       optuna studies as the paper tuned                (./benchmark.sh --tune)
    plots/        the paper's figures and tables of a sweep        (./benchmark.sh --plot)
    peers/        Stable-Baselines3's TD3 and SAC beside the baselines
    speed/        steps/s of the scripts, and the GPU check        (./benchmark.sh --speed)
    experiments/  one experiment each: risk choice, fraction variance, same outputs, quantile gap, critic spread,
                  the horizon, quantile functions side by side
    paths.py      where the project's parts are, and a script of algos/ as a module (shared by all)
    errors.py     a user's mistake: one `error:` line and exit status 2 (shared by all)

Each script runs as a file (`python bench/plots/plot.py DIR`); they import each other as `bench.*`.
"""
