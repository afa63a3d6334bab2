site_name: mole_jax
site_description: >-
  A differentiable JAX simulator of a mole-type burrowing robot steering through layered
  regolith
docs_dir: docs
strict: true

theme:
  name: material
  # The system's fonts, not Google Fonts: the site loads nothing from other hosts, so it
  # reads the same offline (and .ci/browser_check.py fails on any outside request).
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Running mole_jax: usage.md
  - What it does to your process: process.md
  - The model: model.md
  - Configuration keys: configuration.md
  - Gradients: gradients.md
  - Sweeps: sweeps.md
  - What is guaranteed: reliability.md
  - Calibration:
      - calibration.md
      - Calibration studies: calibration/studies.md
  - Design:
      - design.md
      - Design studies: designs/studies.md
  - Rosenbrock solvers: solvers.md
  - The paper's figures:
      - paper.md
      - Claims and verdicts: figures/figures.md
  - Benchmarks:
      - benchmarks.md
      - How they are run: benchmarks/scripts.md
      - Results: benchmarks/results.md
  - Development: development.md
  - API reference:
      - api/index.md
      - Model and parameters: api/model.md
      - Simulation and configuration: api/simulation.md
      - Outputs: api/outputs.md
      - Sweeps: api/sweeps.md
      - Calibration: api/calibration.md
      - Solvers: api/solvers.md
      - Design: api/design.md
      - Figures and command line: api/paper.md

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
