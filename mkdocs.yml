site_name: hj-envs
site_description: >-
  Verified neural Hamilton-Jacobi reachability: Gymnasium envs, DeepReach value networks,
  scenario verification (Lin & Bansal, ICRA 2023) and a safety filter for RL.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/envs_page.py
  - docs/hooks/api_pages.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - autorefs:
      link_titles: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/sphinx_roles.py:SphinxRoles
            docstring_style: google
            docstring_options:
              warnings: false
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Environments: environments.md
  - Safety filter: safety-filter.md
  - Verification and certificates: verification.md
  - Games and disturbances: games.md
  - Randomised layouts: layouts.md
  - Cart-pole and planar quadrotor: classics.md
  - Training and refinement: training.md
  - Adding a system: adding-a-system.md
  - Command line: cli.md
  - Benchmarks and results: benchmarks.md
  - Reproducing the paper: reproducing-the-paper.md
  - Architecture and conventions: architecture.md
  - API reference:
      - Overview: api/index.md
      - safety_filter: api/safety_filter.md
      - safety_filter.trust: api/trust.md
      - safety_filter.verification: api/verification.md
      - safety_filter.filtering: api/filtering.md
      - safety_filter.integrations: api/integrations.md
      - safety_filter.evaluation: api/evaluation.md
      - training: api/training.md
      - hj_envs: api/hj_envs.md
      - hjr: api/hjr.md
