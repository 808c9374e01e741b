site_name: neogrid-jax
docs_dir: docs
nav:
  - Home: index.md
  - Conventions: conventions.md
  - Concepts: concepts.md
  - API: api.md
  - Results: results.md
