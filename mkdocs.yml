site_name: catsac_jax
site_description: CAT-SAC (Soft Actor-Critic with a Curiosity-Aware entropy Temperature) in JAX, end to end on device
docs_dir: docs
site_dir: site
use_directory_urls: false  # pages as usage.html: the site works opened from disk
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    primary: indigo
  font: false  # nothing fetched from the network when a page is opened
nav:
  - Home: index.md
  - Install: install.md
  - Training and every key: usage.md
  - Config keys: config.md
  - The run directory: run-directory.md
  - Plots, evaluation, the viewer, the policy: tools.md
  - From Python: python.md
  - API: api.md
  - Architecture: architecture.md
  - The algorithm: algorithm.md
  - Experiments: experiments.md
  - Performance: performance.md
  - Tests: tests.md
exclude_docs: |
  site_hooks.py
hooks:
  - docs/site_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            members_order: source
            docstring_style: google
            show_if_no_docstring: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  links:
    # The pages link to repository files (sources, results); `site_hooks.py` puts
    # experiments/results/ into the site, and tests/test_docs.py checks every link resolves.
    not_found: warn
    unrecognized_links: warn
