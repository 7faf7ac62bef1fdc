# The documentation site: `python -m mkdocs build --strict` (written to build/site, git-ignored).
# Builds offline: no web fonts (theme.font: false), no plugin that fetches anything, no
# git-revision dates, no external object inventories; math and diagrams are plain text.
site_name: swarm-engage
site_description: >-
  Adversarial swarm engagements with attrition: a batched simulator (P0-P3), PettingZoo /
  Gymnasium / SB3 environments, Bernstein trajectory optimisation and RL defenders.
docs_dir: docs
site_dir: build/site
use_directory_urls: false
strict: true

theme:
  name: material
  font: false
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - toc.follow
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo
      accent: cyan

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # griffe's docstring warnings are off by default: 36 remain in 7 modules (parameters
            # documented in groups, "a, b: ...", unannotated parameters, one continuation line in
            # Simulator.reset), fixable only in the code. See them all with
            # DOCS_DOCSTRING_WARNINGS=true python -m mkdocs build --strict
            docstring_options:
              warnings: !ENV [DOCS_DOCSTRING_WARNINGS, false]
            docstring_section_style: table
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_submodules: false
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            signature_crossrefs: false

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: false
      use_pygments: true
  - pymdownx.inlinehilite

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - Quickstart: quickstart.md
  - The model:
      - Specification: MODEL.md
      - Readings and summary: readings.md
  - Simulator: simulator.md
  - Environments: environments.md
  - RL libraries:
      - Tested clients: rl-libraries.md
      - AgileRL and BenchMARL recipes: integrations.md
  - Optimiser and findings:
      - Bernstein optimiser: optimizer.md
      - The paper's findings: findings.md
      - "Open-loop plans under P0": p0_plans.md
      - "Which model to plan in (100 bodies)": which_model.md
  - Training:
      - Training defenders: training.md
      - Learning (SB3): learning.md
      - PPO in P2 (experiments): ppo_p2_drift.md
  - Closed loop: closed-loop.md
  - Comparisons and sweeps:
      - Comparisons: comparisons.md
      - Leaderboard (task distributions): leaderboard.md
      - Parameter sweeps: sweeps.md
  - Command line: cli.md
  - Benchmarks and performance:
      - Overview and timings: benchmarks.md
      - Measurements in detail: performance.md
  - API reference:
      - api/index.md
      - swarm_env: api/swarm_env.md
      - swarm_env.sim: api/sim.md
      - swarm_env.sim.kernels: api/kernels.md
      - swarm_env.envs: api/envs.md
      - swarm_env.viz: api/viz.md
      - agents: api/agents.md
      - agents.optimizer: api/optimizer.md
      - train: api/train.md
      - train.trainers: api/trainers.md
