site_name: neuroflock
site_description: Learn distributed flocking controllers from a centralized MPC (JAX)
repo_url: https://github.com/neuroflock/neuroflock
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest
hooks:
  - scripts/mkdocs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true
nav:
  - Home: index.md
  - Guide:
      - Installation: guide/installation.md
      - Simulating: guide/simulating.md
      - Evaluating: guide/evaluating.md
      - Training your own controller: guide/training.md
      - Writing your own scenario: scenarios.md
      - The safety filter: guide/safety.md
      - Robustness sweeps: guide/robustness.md
      - Large flocks: scaling.md
      - The cluster: cluster.md
      - Environments: environments.md
  - Concepts:
      - The paper's method: concepts/method.md
      - CMPC and DMPC: mpc.md
      - Learning from CMPC: learning.md
      - The set controller: concepts/set_controller.md
      - Message passing: message_passing.md
      - The safety filter's proof: safety.md
      - Robustness model: robustness.md
      - Architecture: architecture.md
  - Results:
      - Results: results.md
      - "Generated: the paper's tables": results/index.md
      - "Generated: robustness": results/robustness.md
      - "Generated: safety": results/safety.md
  - Reference:
      - Command line: reference/cli.md
      - Config fields: reference/config.md
      - Model file format: reference/model_format.md
      - Model catalogue: models.md
      - Python API: reference/api.md
  - Changelog: changelog.md
