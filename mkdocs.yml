site_name: mvem-fdi
site_description: Hendricks mean value engine model in JAX and RBF-network fault detection and isolation
repo_name: mvem-fdi
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            heading_level: 2
            filters: ["!^_[^_]"]
            scoped_crossrefs: true
            relative_crossrefs: true
nav:
  - Home: index.md
  - Getting started: getting_started.md
  - How-to:
      - Simulate and replay a trace: howto/simulate.md
      - Closed loop and PID tuning: howto/closed_loop.md
      - Train an RBF model: howto/training.md
      - Detection and isolation: howto/detection.md
      - Sweeps (TOML reference): howto/sweeps.md
      - Fit engine parameters: howto/fitting.md
      - Benchmark: howto/benchmarking.md
      - Robustness and online adaptation: howto/robustness.md
      - Diagnose a recorded log: howto/diagnose.md
  - Examples: examples.md
  - Against peers' code: peers.md
  - Reference:
      - Engine model and parameters: engine.md
      - Engine equations: equations.md
      - Scoring rules: scoring.md
      - Architecture: architecture.md
      - Performance notes: performance.md
      - Committed benchmark: bench/bench.md
      - API mvem_jax: api/mvem_jax.md
      - API fdi: api/fdi.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
