"""What bench/tuning/tune.py (which runs the studies) and bench/tuning/report.py (which reads them) share:
the protocol's constants, the storage, and a study as a worker loads it."""

import warnings

PRUNE_AFTER = 1 / 3  # the median pruner from a third of the steps on
STARTUP_TRIALS = 5  # optuna's default: the pruner waits for 5 finished trials to take a median of
SCORE_EVALS = 5  # a trial's score: the mean of its last 5 evaluations, the sweep's rliable score
TRIAL_SEED = 1  # every trial the same seed: trials differ by their parameters alone


def open_storage(url: str):
    """An optuna storage: `journal:FILE` (a journal file, e.g. on a cluster's shared file system) or
    any RDB URL (sqlite:///FILE, postgresql://..., mysql://...)."""
    import optuna
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock
        path = url[len("journal:"):]
        # the open() lock: symlinks are not atomic on every network file system
        return optuna.storages.JournalStorage(JournalFileBackend(path, lock_obj=JournalFileOpenLock(path)))
    engine = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else None  # workers write at once
    return optuna.storages.RDBStorage(url, engine_kwargs=engine)


def quiet_optuna():
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


def load(config: dict, spec: dict, worker: int = 0):
    """The study of `spec` with the median pruner and this worker's TPE sampler, seeded from
    --sampler-seed, the worker's index and the trials the study holds already: parallel workers, and a
    command run again, draw other startup sets (the same seed again would repeat the same ones)."""
    import optuna
    pruner = optuna.pruners.MedianPruner(n_startup_trials=STARTUP_TRIALS,
                                         n_warmup_steps=int(config["total_timesteps"] * PRUNE_AFTER))
    study = optuna.load_study(study_name=spec["name"], storage=open_storage(config["storage"]), pruner=pruner)
    seed = (config["sampler_seed"] * 1_000_003 + worker * 10_007 + len(study.get_trials(deepcopy=False))) % 2**32
    study.sampler = optuna.samplers.TPESampler(seed=seed)
    return study


def folder_of(trial) -> str:
    return trial.user_attrs.get("folder") or f"trial_{trial.number:04d}"
