site_name: DECSMU mission planner
site_description: A MAVLink mission-planner service for multi-UAV coverage search (DECSMU)
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guide:
      - planner serve: serve.md
      - planner replay: replay.md
      - sim_vehicle: sim_vehicle.md
      - planner run and baselines: run.md
      - Maps: maps.md
      - Configuration: configuration.md
      - Security: security.md
      - Sweeps and clusters: clusters.md
      - ArduPilot SITL: ardupilot.md
      - Tests: testing.md
      - Fuzzing: fuzzing.md
      - Package layout: layout.md
  - Design:
      - The algorithm as implemented: design/algorithm.md
      - Coverage mode territory: design/territory.md
      - Mission protocol on lossy links: design/mission-protocol.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
  - Archive:
      - Territory tuning diary: archive/tuning.md
      - Earlier measurements: archive/measurements.md
