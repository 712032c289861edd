site_name: zenoh-formation
site_description: Decentralized observer-controller for multi-robot centroid and formation tracking, with a Zenoh peer-to-peer runtime
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - attr_list
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - mkdocs-click

nav:
  - Home: index.md
  - Using it:
      - CLI reference: cli.md
      - Runs and their files: outputs.md
      - Scenario files: scenarios.md
      - Faults and the panel: faults.md
      - Fault detection: fdi.md
      - Resilience: resilience.md
      - Sweeps: sweeps.md
      - Foxglove: foxglove.md
  - Running it apart:
      - Deployment: deployment.md
      - Security: security.md
      - Records: records.md
      - Runtime protocol: protocol.md
  - Inside:
      - Architecture: architecture.md
      - Equations: equations.md
      - Zenoh notes: zenoh.md
      - Scaling: scaling.md
      - Performance: performance.md
