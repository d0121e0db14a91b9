# The docs site: `pip install -e '.[docs]'` (the dev extra includes it), then `mkdocs serve`, or
# `mkdocs build --strict` as CI does. The reference pages are generated from the code:
# `python -m augbot.cli.reference docs` (a test fails when they differ).
site_name: augbot
site_description: Indoor location for robots and tagged assets from UWB ranges and inertial sensors
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guide:
      - Using the commands: guide/commands.md
      - Configuration: guide/configuration.md
      - Robot mode: guide/robot.md
      - Install on the Pi: guide/install-pi.md
      - Simulator: guide/simulator.md
      - Estimators: guide/estimators.md
      - Recordings and replay: guide/recordings.md
      - Comparing algorithms: guide/studies.md
      - Importing your data: guide/importing.md
      - Bring your own data: guide/your-data.md
      - Setting up anchors: guide/survey.md
      - Two tags for heading: guide/two-tags.md
      - Live view: guide/live-view.md
      - MQTT and security: guide/mqtt.md
  - Reference:
      - Configuration keys: reference/config.md
      - Commands: reference/commands.md
      - Messages and topics: reference/messages.md
      - Parts and layers: reference/parts.md
  - How it is built: design.md
  - Benchmarks: benchmarks.md
  - Development: development.md
