# Documentation site: `mkdocs build --strict` (run by .ci/run) turns every warning into an error.
# Install the tools with `python -m pip install -e ".[docs]"`; preview with `mkdocs serve`.
site_name: torchrl-ood
site_description: Out-of-distribution detection for reinforcement-learning agents, as a TorchRL plugin
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  _hooks/
hooks:
  - docs/_hooks/source_tree.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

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
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

extra_javascript:          # renders the $...$ formulas (pymdownx.arithmatex); needs a network connection to view
  - js/mathjax-config.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/docs-src]  # made by docs/_hooks/source_tree.py
          options:
            extensions:
              - docs/_hooks/griffe_examples.py
            docstring_style: google
            docstring_options:
              ignore_init_summary: false
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_if_no_docstring: false
            heading_level: 3

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Tutorials:
      - Monitor your policy with fit_monitor: monitor-with-fit-monitor.md
      - Monitor your own env: monitor-your-env.md
      - Monitor a dm-control task: monitor-dm-control.md
      - Perturbations: perturbations.md
      - Fallback policies and training hooks: fallback.md
  - Detectors:
      - Baselines: baselines.md
      - Sequential detection: sequential.md
  - Results:
      - Fallback results: fallback-results.md
      - Detector speed: performance.md
  - Hardening: hardening.md
  - Design: design.md
  - Policies (model cards): policies.md
  - Benchmark results:
      - Summary and tables: results.md
      - Per disturbance (Table 7): results-per-disturbance.md
      - The paper's parameters: paper-parameters.md
      - DEXTER and time-correlated noise: dexter.md
      - Generalisation panel: panel.md
  - API reference:
      - api/index.md
      - Top-level package: api/package.md
      - Detectors: api/detectors.md
      - Baselines: api/classical.md
      - DEXTER and the episode baseline: api/dexter.md
      - Sequential detection: api/sequential.md
      - Residual monitor, fit_monitor: api/monitor.md
      - OOD transform: api/ood-transform.md
      - Perturbations: api/perturbations.md
      - Fallback policy: api/fallback.md
      - Training-loop hook: api/hooks.md
      - Scores: api/scores.md
      - Thresholds: api/thresholds.md
      - Metrics: api/metrics.md
      - Evaluation: api/evaluation.md
      - Visibility oracle: api/oracle.md
      - Data: api/data.md
      - Checkpoints: api/checkpoint.md
      - Task suite: api/envs.md
      - TD3 trainer: api/trainers.md
      - Benchmark: api/benchmark.md
      - Command line: api/cli.md
