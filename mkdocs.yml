site_name: lmpc (diesel-lmpc)
site_description: QP-centric linearized MPC of diesel-engine NOx and soot
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - docs/hooks.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_if_no_docstring: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 2
  - mkdocs-jupyter:
      execute: false
      include_source: true
      ignore_h1_titles: true
exclude_docs: |
  hooks.py
  execute_notebooks.py
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Case files: case-files.md
  - The paper reproduction:
      - EMPC and lmpc reproduce: empc.md
      - Results of the last full run: reproduce-results.md
  - Bring your own engine data:
      - Dynamometer data format: data-format.md
      - Models and training: models.md
      - Calibration and envelope: calibration.md
      - Diagnose your models (lmpc diagnose): diagnose.md
  - Controllers and solvers:
      - Airpath MPC: airpath.md
      - Solver comparison and trade-off: studies.md
      - Real time on 2 cores: realtime.md
      - Faults survived, nothing lost: faults.md
      - State estimation (EKF, MHE): estimation.md
      - Peers (acados, do-mpc): peers.md
  - Architecture: ARCHITECTURE.md
  - Signals and units: signals.md
  - CLI reference: cli.md
  - API reference:
      - Case files and paths: api/case.md
      - Problem description and QP: api/ocp.md
      - Controllers: api/control.md
      - Estimation: api/estimation.md
      - Plant, cycles and simulation: api/sim.md
      - Networks and data: api/nn.md
  # - Notebooks: added by docs/hooks.py from docs/notebooks/*.ipynb (the executed notebooks)
