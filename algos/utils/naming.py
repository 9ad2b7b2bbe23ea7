"""How a run is named: its setting label, the flags of its config that change the task or what it
optimises. One spelling for the run folders (utils.run), algos/evaluate.py and bench/plots/runs.py.
Light to import: no torch."""

from tasks.stochastic import NOISE_FLAGS

# IQN's forced-fraction flags -> their short names (uniform, the default, is not named)
FRACTION_FLAGS = {"tau_sampling": "tau", "tau_sampling_target": "tautarget"}


def setting_parts(config: dict) -> list:
    """The non-default stochastic-task, forced-fraction and risk flags of a config (Args as a dict,
    or a run's config.json, whose risk_param is the distortion's eta), in this order:
    ["rnoise1", "sticky0.25", "tau-beta0.3,0.3", "cvar0.25"]; [] for the defaults."""
    parts = [f"{short}{config[name]:g}" for name, short in NOISE_FLAGS.items() if config.get(name)]
    parts += [f"{short}-{config[name].replace(':', '')}" for name, short in FRACTION_FLAGS.items()
              if config.get(name, "uniform") != "uniform"]
    if config.get("risk", "neutral") != "neutral":
        parts.append(f"{config['risk']}{config['risk_param']:g}")
    return parts


def setting_label(config: dict) -> str:
    """setting_parts joined by "__": "" for the defaults, else e.g. "rnoise1__sticky0.25__cvar0.25"."""
    return "__".join(setting_parts(config))


def run_name(config: dict, algo: str, stamp: int) -> str:
    """The default run folder: ENV__ALGO__N<n>__s<seed>[__<setting>]__<stamp>; an expected-value
    agent (no n_quantiles) has no N part."""
    env = config["env"].replace(":", "_").replace("/", "_")
    n = f"__N{config['n_quantiles']}" if config.get("n_quantiles") is not None else ""
    setting = "".join(f"__{part}" for part in setting_parts(config))
    return f"{env}__{algo}{n}__s{config['seed']}{setting}__{stamp}"
