# The docs as a site: `pip install -r requirements-docs.txt`, then `mkdocs serve` (http://127.0.0.1:8000)
# or `mkdocs build --strict` (into site/). The pages are docs/; the home page is README.md, made a page
# by docs/site_hooks.py, which also turns links to files outside docs/ (the scripts) into plain text.
site_name: Distributional TD3 and SAC
site_description: QR, IQN and FQF critics for TD3 and SAC, single-file scripts, with measured answers to the paper's questions
docs_dir: docs
site_dir: site
exclude_docs: |
  site_hooks.py
hooks:
  - docs/site_hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/weather-night, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/weather-sunny, name: Light mode}
plugins:
  - search
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.highlight
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
validation:
  nav:
    omitted_files: info
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Algorithms:
      - QR (fixed fractions): algorithms/qr.md
      - IQN (sampled fractions): algorithms/iqn.md
      - FQF (learned fractions): algorithms/fqf.md
      - The expected-value baselines: algorithms/baselines.md
  - Features: features.md
  - Results:
      - results/README.md
      - Pendulum-v1, 20k: results/pendulum.md
      - Hopper, 50k: results/hopper50k.md
      - Fraction sampling and target weights: results/fraction-sampling.md
      - Stochastic tasks: results/stochastic.md
      - Risk: results/risk.md
      - Baselines beside SB3: results/baselines.md
      - MuJoCo, 50k: results/mujoco50k.md
      - Learning rates: results/learning-rates.md
      - The quantile gap: results/quantile-gap.md
      - Hopper to 200k: results/horizon.md
      - Ant, 100k, ten agents: results/ant100k.md
      - Hopper, N = 7 against 51: results/hopper-resolution.md
      - Tuning on Pendulum: results/tune-pendulum.md
      - Ant and Humanoid, 100k, one seed: results/ant-humanoid100k.md
  - Speed: speed.md
  - Plot outputs: plot-outputs.md
  - Testing: testing.md
