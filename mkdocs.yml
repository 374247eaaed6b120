site_name: torchrl-lcbt
site_description: LCBT and oracle action-manipulation attacks as TorchRL transforms
repo_name: torchrl-lcbt
docs_dir: docs
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/api_source.py
  - docs/hooks/mathjax.py
theme:
  name: material
  # No web fonts: the site loads nothing from outside (the system fonts are used).
  font: false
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
  # The tutorial's code is included from docs/examples/ (the file the test suite runs).
  - pymdownx.snippets:
      base_path: [docs/examples]
      check_paths: true
extra_css:
  - stylesheets/extra.css
# MathJax ships with the site (docs/hooks/mathjax.py): no CDN.
extra_javascript:
  - javascripts/mathjax.js
  - assets/mathjax/tex-mml-chtml.js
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
            # Sphinx roles and math of the docstrings as links and MathJax (docs/hooks/sphinx_roles.py).
            extensions:
              - docs/hooks/sphinx_roles.py:SphinxRoles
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
  - Results:
      - Overview: results.md
      - Env 1 Slider: results/slider.md
      - Env 2 Vehicle-2D: results/vehicle2d.md
      - Env 3 Vehicle-5D: results/vehicle5d.md
      - Variants (faster setting): results/variants.md
      - Discussion: results/discussion.md
  - Beyond the paper: beyond.md
  - Performance: performance.md
  - FAQ: faq.md
  - API reference: api.md
