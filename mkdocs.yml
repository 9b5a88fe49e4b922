site_name: morph-sitl
site_description: A MAVLink SITL autopilot for a variable-span morphing aircraft, flown with a DAIML-learned model and a CSDRE Nash game
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - search.highlight
    - content.code.copy

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

# The result files are reached from results/index.md, not the nav.
not_in_nav: |
  /results/**

# A broken link or a page missing from the files fails `mkdocs build --strict` (make docs, .ci/run).
validation:
  omitted_files: warn      # a page missing from the nav fails the build
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - User guide:
      - Getting started: user-guide.md
      - The MAVLink interface: mavlink.md
      - Ground stations and signing: ground-station.md
      - Scenarios: scenarios.md
      - Campaigns: campaigns.md
      - Wind: wind.md
  - The method:
      - The learning stage: learning-stage.md
      - Unknown aircraft, coverage, adaptation: learning.md
      - The controllers: controllers-overview.md
      - Designs, limits, shaper, jams: controllers.md
      - The predictive baseline (MPC): mpc.md
      - The controllers' API: controllers-api.md
      - Metrics and fair baselines: metrics.md
      - Where the paper is ambiguous or wrong: paper.md
  - Results:
      - Benchmarks: benchmarks.md
      - Performance: performance.md
      - Result files: results/index.md
  - Reference:
      - Command lines: reference/cli.md
      - Parameters: reference/parameters.md
  - Development:
      - Design: design.md
      - Architecture: architecture.md
      - Development (tests, lint, extras): development.md
      - Dependencies and repository: repository.md
