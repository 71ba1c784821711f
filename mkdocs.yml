site_name: Bellwether
site_description: Benchmark and robustness harness for value-based RL agents on TorchRL
docs_dir: docs
site_dir: site
# docs/hooks/ holds build code, not pages
exclude_docs: |
  /hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# reference/components.md and reference/metric-names.md are rendered from the code at build time
hooks:
  - docs/hooks/reference.py

# `mkdocs build --strict` (make docs) turns each of these warnings into a failed build: a link
# or nav entry to a missing page, a missing #anchor, an absolute link, a page left out of nav.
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

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorial: tutorial.md
  - Reference:
      - Suite format: reference/suite.md
      - CLI: reference/cli.md
      - Components: reference/components.md
      - Metric names: reference/metric-names.md
  - Components:
      - Level families: families.md
      - Agents and critics: agents.md
      - Attacks: attacks.md
      - Detectors and defenses: detectors.md
  - Metrics: metrics.md
  - Store and export: store.md
  - Leaderboard: leaderboard.md
  - Pytest plugin and CI: pytest-plugin.md
  - Scaling and resume: scaling.md
  - Extending: extending.md
  - Design: design.md
  - Measurements:
      - measurements/index.md
      - Throughput: measurements/throughput.md
      - Detector cost: measurements/detector-cost.md
      - Detection quality: measurements/detection-quality.md
      - Defenses: measurements/defenses.md
      - Reproducibility: measurements/reproducibility.md
