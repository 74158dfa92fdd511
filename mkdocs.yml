site_name: hodata
site_description: Hand-object reconstruction datasets as one sharded WebDataset format
repo_url: https://github.com/hodata/hodata
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - scripts/mkdocs_hooks.py
markdown_extensions:
  - tables
  - admonition
  - toc: {permalink: true}
  - pymdownx.superfences
  - pymdownx.snippets: {base_path: ["."], check_paths: true}
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options: {show_source: false, docstring_style: sphinx, show_root_heading: true, heading_level: 3}
validation:
  links: {not_found: warn, anchors: warn, absolute_links: warn, unrecognized_links: warn}
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Datasets:
      - DexYCB: datasets/dexycb.md
      - HO-3D: datasets/ho3d.md
      - ObMan: datasets/obman.md
      - FHB: datasets/fhb.md
      - OakInk-Image: datasets/oakink.md
  - Converting: converting.md
  - Outputs:
      - What an output holds: output.md
      - Sample schema: schema.md
      - Reading shards: reading.md
      - Statistics, pictures, cards: reports.md
      - Browsing samples: browse.md
  - Loader:
      - Streaming into PyTorch: loader.md
      - Object storage: remote.md
  - Model:
      - MANO and evaluation: evaluation.md
      - Training: training.md
      - The model: model.md
      - Recipes: recipes.md
  - Reference:
      - CLI: cli.md
      - Python API: api.md
  - Reliability: reliability.md
  - Benchmarks: benchmarks.md
  - Project layout: layout.md
  - Citing and licences: citing.md
  - Changelog: changelog.md
