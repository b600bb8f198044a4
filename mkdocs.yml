site_name: sb3-crowdswitch
site_description: >-
  Crowd-aware robot navigation that switches between a learned Stable-Baselines3 policy and ORCA
  using a graph normalizing flow.
copyright: sb3-crowdswitch developers, MIT licence

# `mkdocs build --strict` must pass offline (tests/test_docs.py runs it).
strict: true
use_directory_urls: false
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

exclude_docs: |
  _hooks/
  schemas/

theme:
  name: material
  font: false # no web fonts: the site works offline
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle:
        icon: material/weather-night
        name: dark mode
    - scheme: slate
      primary: indigo
      toggle:
        icon: material/weather-sunny
        name: light mode

hooks:
  - docs/_hooks/sphinx_roles.py
  - docs/_hooks/generated_tables.py

# result files the pages link to (a sweep's tables.md), not pages of their own
not_in_nav: |
  data/*.md
nav:
  - Home: index.md
  - Getting started:
      - Install: install.md
      - Quickstart: quickstart.md
  - User guide:
      - Environments: environments.md
      - Batched ORCA: orca.md
      - AWAC: awac.md
      - Datasets: datasets.md
      - Administrator and shield: shield.md
      - Agents to shield (PPO, SAC, TQC): agents.md
      - On a robot (ROS 2): ros.md
      - Perceived crowds: perception.md
  - Reproduction:
      - Running it: reproduce.md
      - Sweeps (local and Ray): sweeps.md
      - Results: results.md
  - Extending: extending.md
  - API reference:
      - crowdsim: api/crowdsim.md
      - crowdsim.orca: api/orca.md
      - sb3_crowdswitch: api/sb3_crowdswitch.md
      - Flows and shield: api/switching.md
  - Citation: citation.md

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [envs, .]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            merge_init_into_class: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            docstring_section_style: list
