"""The docs (issue 49): the site builds in strict mode (no broken link, no missing image, no bad anchor),
the README's relative links resolve, and every TensorBoard tag and CSV column a short run writes is
explained on its family's algorithm page."""

import csv
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, load_algo, tiny_for, train_in_process

LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)\)")
FAMILY_PAGE = {"sac_qr": "qr.md", "sac_iqn": "iqn.md", "sac_fqf": "fqf.md", "sac": "baselines.md"}


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None or shutil.which("mkdocs") is None,
                    reason="mkdocs is not installed (pip install -r requirements-docs.txt; CI installs it)")
def test_the_site_builds_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                          cwd=REPO_ROOT, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for page in ("index.html", "algorithms/qr/index.html", "algorithms/iqn/index.html", "algorithms/fqf/index.html",
                 "algorithms/baselines/index.html", "results/horizon/index.html"):
        assert (tmp_path / "site" / page).exists(), page
    # the README is the home page, its links into docs/ made the site's
    home = (tmp_path / "site" / "index.html").read_text()
    assert 'href="algorithms/qr/"' in home and "docs/algorithms" not in home
    assert "arithmatex" in (tmp_path / "site" / "algorithms" / "fqf" / "index.html").read_text()  # math rendered


def test_the_readmes_relative_links_resolve():
    text = (REPO_ROOT / "README.md").read_text()
    missing = []
    for target in LINK.findall(text):
        if re.match(r"^(?:[a-z][a-z0-9+.-]*:|#)", target, re.I):
            continue
        path = target.split("#")[0]
        if not (REPO_ROOT / path).exists():
            missing.append(target)
    assert not missing, missing
    assert len(LINK.findall(text)) > 20  # the pattern finds the links


def test_the_site_hooks_rewrite_links():
    spec = importlib.util.spec_from_file_location("site_hooks", REPO_ROOT / "docs" / "site_hooks.py")
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    readme = "[a](docs/results/horizon.md#x) [b](algos/sac_qr.py) ![c](docs/figures/a.png) [d](https://x.org) [e](#y)"
    assert hooks.rewrite_links(readme, "README.md", "index.md") == \
        "[a](results/horizon.md#x) b ![c](figures/a.png) [d](https://x.org) [e](#y)"
    page = "[back](../../README.md) [s](../speed.md) [t](../../tests/test_docs.py) [f](../figures/horizon/archive)"
    assert hooks.rewrite_links(page, "docs/results/horizon.md", "results/horizon.md") == \
        "[back](../index.md) [s](../speed.md) t f"


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """One tiny Pendulum run of each of sac_qr, sac_iqn, sac_fqf and sac, calibration on (1 rollout)."""
    runs = {}
    for name in FAMILY_PAGE:
        out = tmp_path_factory.mktemp(f"docs_{name}")
        args = dict(tiny_for(name), env="Pendulum-v1", total_timesteps=300, learning_starts=100, eval_freq=150,
                    log_freq=50, calibration_episodes=1, output_dir=str(out), run_name="run")
        train_in_process(load_algo(name), args)
        runs[name] = out / "run"
    return runs


@pytest.mark.parametrize("name", list(FAMILY_PAGE))
def test_every_logged_tag_and_column_is_explained_on_its_page(name, short_runs):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = short_runs[name]
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0, "histograms": 0, "images": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"]) | set(acc.Tags()["histograms"]) | set(acc.Tags()["images"])
    assert "values/q_mean" in tags and "eval/calibration_w1" in tags  # the run wrote what it promises
    columns = set()
    for table in ("eval.csv", "calibration.csv"):
        with open(run / table) as f:
            columns |= set(next(csv.reader(f)))
    page = (REPO_ROOT / "docs" / "algorithms" / FAMILY_PAGE[name]).read_text()
    # a family page explains its own and links to QR's for the shared ones
    explained = page + (REPO_ROOT / "docs" / "algorithms" / "qr.md").read_text()
    missing = sorted(t for t in tags if f"`{t}`" not in explained)
    missing += sorted(c for c in columns if f"`{c}`" not in explained and f"`step,{c}" not in explained
                      and f",{c}," not in explained and f",{c}`" not in explained and f"`{c}," not in explained)
    assert not missing, f"{name}: not explained on docs/algorithms/{FAMILY_PAGE[name]} (or qr.md): {missing}"
    if name == "sac_fqf":  # FQF's own tags on its own page
        own = {t for t in tags if "fraction" in t}
        assert own and all(f"`{t}`" in page for t in own), own
