site_name: torchrl-lcbt
site_description: LCBT and oracle action-manipulation attacks as TorchRL transforms
repo_name: torchrl-lcbt
docs_dir: docs
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/api_source.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          # The torchrl_lcbt namespace as installed (envs/ and trainers/ inside), linked by
          # docs/hooks/api_source.py.
          paths: [build/api-src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Attack your own pipeline: attack-your-pipeline.md
  - Threat model and algorithm: algorithm.md
  - The oracle attack: oracle.md
  - Parameters: parameters.md
  - Batched use: batched.md
  - Multi-process and Ray: multiprocess.md
  - Logging and dashboards: logging.md
  - Environments:
      - Overview: envs/index.md
      - Env 1 Slider: envs/slider.md
      - Env 2 Vehicle-2D: envs/vehicle2d.md
      - Env 3 Vehicle-5D: envs/vehicle5d.md
      - Env speed: envs/performance.md
  - Results: results.md
  - Beyond the paper: beyond.md
  - Performance: performance.md
  - FAQ: faq.md
  - API reference: api.md
