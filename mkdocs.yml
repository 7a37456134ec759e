site_name: jaxmpc
site_description: Linear MPC and LQG in JAX, batched, jitted and differentiable
docs_dir: docs
strict: true
exclude_docs: hooks.py
hooks:
  - docs/hooks.py
theme:
  name: material
nav:
  - Getting started: index.md
  - User guide:
      - Designs and the closed loop: guide/designs.md
      - Studies, sweeps and paired comparisons: guide/studies.md
      - Tuning: guide/tuning.md
      - More designs and the solvers: guide/more.md
  - Performance: performance.md
  - Corrections to the printed equations: corrections.md
  - Conventions and layout: conventions.md
  - The QP solver: qp.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Design layer: api/design.md
      - QP solver: api/qp.md
      - Controllers and the closed loop: api/controllers.md
      - Studies, summaries, sweeps and tuning: api/studies.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: false
            members_order: source
            filters: public
            heading_level: 3
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
