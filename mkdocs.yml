site_name: neogrid-jax
docs_dir: docs
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Conventions: conventions.md
  - Concepts: concepts.md
  - Real grids (SimBench): simbench.md
  - Multiphase feeders (OpenDSS): multiphase.md
  - From study to field: field.md
  - Decisions under forecast error: uncertainty.md
  - Devices and sharding: parallel.md
  - Design: design.md
  - API:
      - Overview: api.md
      - Feeders and grids: reference/grids.md
      - Exact power flow: reference/powerflow.md
      - Profiles and datasets: reference/data.md
      - Surrogates: reference/surrogates.md
      - VVO: reference/vvo.md
      - Decisions under forecast error: reference/uncertainty.md
      - VVC: reference/vvc.md
      - From study to field: reference/field.md
      - Fixed-point solvers: reference/solvers.md
      - Tables and metrics: reference/metrics.md
      - Devices and errors: reference/devices.md
  - Results: results.md
hooks:
  - docs/hooks.py
plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - griffe_inherited_docstrings
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            scoped_crossrefs: true
            relative_crossrefs: true
            signature_crossrefs: false
            show_signature_annotations: false
