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
  - API: api.md
  - Results: results.md
