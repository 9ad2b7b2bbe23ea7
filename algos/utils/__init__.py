"""What is not the method, written once and imported by the six scripts (the scripts hold the method;
distribution is imported by evaluate.py and bench/ only).

    run          RunArgs (the flags every script shares), Run (run folder, config, TensorBoard,
                 eval.csv, checkpoint/resume, evaluation, model.pt, summary), main() and its exit codes
    envs         make_env (Box checks, Bullet ids, stochastic tasks), to_env_action, evaluate
    buffer       the replay buffer
    checkpoint   atomic saves, checkpoint.pt loading, the random states
    compile      compile_update (torch.compile; on CUDA each update one captured CUDA graph), fallbacks
    ensemble     EnsembleLinear (the twin critics as one batched module), frozen_view
    calibration  the critic's return distribution against rollouts (--calibration-episodes)
    distribution the critic's return distribution as pictures (evaluate.py --distribution,
                 --distribution-plot; bench/experiments/quantile_functions.py), on calibration's hooks
    risk         the distortions of fractions (--risk) and their inverses
    video        MP4s of episodes, one frame after the reset and one per step (--capture-video,
                 evaluate.py --video, distribution's panels)
    tracking     Weights & Biases (--track)
    naming       the setting label of a run's folder (no torch: bench/plots/runs.py reads it)
    checks       UserError (one `error:` line, exit 2) and the checks of the flags
    forced_fractions  IQN's --tau-sampling distributions of the training and target fractions

No module here imports a script. The stochastic-task wrappers are in tasks/stochastic.py.
"""
