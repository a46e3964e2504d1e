# The documentation site: `mkdocs build --strict` (tests/test_docs.py builds it too).
# mkdocs + mkdocstrings: the user guide is plain Markdown like the README, and griffe reads the
# package and its `_core.pyi` stub statically, so the API reference needs no build of the extension.
site_name: sparsedeform
site_description: Detail-preserving controllable deformation from sparse examples (Huang et al., TVCG)
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /hooks/
  /src/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn
hooks:
  - docs/hooks/cli_reference.py
  - docs/hooks/table_pipes.py
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: numpy
            allow_inspection: false
            extensions:
              - docs/hooks/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3
            merge_init_into_class: true
nav:
  - Home: index.md
  - User guide:
      - Data and control points: guide/data.md
      - Training and choosing a method: guide/training.md
      - Driving the model: guide/driving.md
      - Driving by IK: guide/ik.md
      - Registering raw scans: guide/registration.md
      - Registration with real marker placement: registration-results.md
      - The detail layer: guide/details.md
      - The viewer: guide/viewer.md
      - Exporting rigs (glTF, USD): guide/export.md
  - Examples: examples.md
  - Python API: api.md
  - Command line: cli.md
  - File formats: formats.md
  - Results: results.md
  - Performance: performance.md
  - Robustness to bad input: robustness.md
  - Method notes: method-notes.md
