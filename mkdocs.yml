site_name: ehs_jax
site_description: A differentiable, batched JAX simulator of an electro-hydraulic servo system under adaptive robust control
docs_dir: docs
# results/ (docs/results_files) holds the experiments' Markdown tables: pages include them, they are not pages
exclude_docs: |
  results_files/**/*.md
# strict mode (--strict, as CI builds) turns these into errors: broken links and anchors fail the build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
hooks:
  - mkdocs_hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # many parameters are unannotated, their types stated in the prose
              warn_missing_types: false
              # the docstrings group parameters that share a description ("solver, rtol, atol: as in simulate"),
              # which griffe's Google parser reads as one parameter missing from the signature
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  # results pages include the tables their experiment writes (results/<study>/tables.md); a missing file fails the build
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
nav:
  - Home: index.md
  - Usage: usage.md
  - API reference: api.md
  - Theory and implementation: theory.md
  - The integration engine: engine.md
  - The two-chamber cylinder: two_chamber.md
  - Runs across processes: distributed.md
  - Results:
      - Controller comparison: results/compare.md
      - Robustness study: results/robustness.md
      - Gain tuning: results/tuning.md
      - Every controller tuned: results/campaign.md
  - Performance: performance.md
  - Checks of the law: trust.md
  - Development log: history.md
