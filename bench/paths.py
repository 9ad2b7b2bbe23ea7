"""Where the project's parts are, for every bench/ script, and a script of algos/ as a module."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # the project root
ALGOS_DIR = ROOT / "algos"


def algos_on_path():
    """Put algos/ on sys.path: its scripts import utils.* and tasks.* from it."""
    if str(ALGOS_DIR) not in sys.path:
        sys.path.insert(0, str(ALGOS_DIR))


def load_algo(name: str):
    """algos/<name>.py as the module `algos_<name>`, with algos/ on sys.path; registered in
    sys.modules, where dataclasses look their module up."""
    algos_on_path()
    spec = importlib.util.spec_from_file_location(f"algos_{name}", ALGOS_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
