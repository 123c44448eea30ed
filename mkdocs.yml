site_name: dmtjax
site_description: The Dual Marching Tetrahedra surface of densities and its constrained, differentiable smoothing, in JAX.
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # the system fonts: no request to a font service, the site works offline
  features:
    - content.code.copy
    - navigation.sections

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts: concepts.md
  - How to choose: how-to-choose.md
  - Criteria: criteria.md
  - Projection: projection.md
  - Large meshes: scale.md
  - Reproduction: reproduction.md
  - Gallery: gallery.md
  - Architecture: architecture.md
  - Benchmarks:
      - Real scans: benchmarks/bench_realscan.md
      - Comparing solvers on a scan: benchmarks/bench_realscan_compare.md
      - Label maps: benchmarks/bench_labels.md
      - Relaxation: benchmarks/bench_relax.md
      - Criteria per step: benchmarks/bench_optimize.md
      - Extraction: benchmarks/bench_extract.md
      - Files: benchmarks/bench_write.md
      - Several devices: benchmarks/bench_shard.md
      - Start-up: benchmarks/bench_startup.md
  - API:
      - api/index.md
      - Extraction: api/extraction.md
      - Surfaces: api/surface.md
      - Verification: api/verification.md
      - Projection: api/projection.md
      - Smoothing: api/smoothing.md
      - Criteria: api/criteria.md
      - Files: api/io.md
      - Figures: api/plot.md
      - Command line: api/cli.md

exclude_docs: |
  hooks/
  images/*.py
  figures/captions.yml

hooks:
  - docs/hooks/gallery.py
  - docs/hooks/math.py  # formulas to MathML at build time: no MathJax, no network

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/roles.py:SphinxRoles
            docstring_style: google
            docstring_options:
              warn_missing_types: false  # types live in the signatures (jaxtyping), not the docstrings
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2
