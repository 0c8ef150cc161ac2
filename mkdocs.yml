site_name: hitl_app
site_description: Human-in-the-loop studies of adaptive shared control as an LQ differential game
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
exclude_docs: |
  gen_log_format.py
nav:
  - Home: index.md
  - User guide:
      - Serving a session: guide/serve.md
      - The participant's page: guide/participant.md
      - Running a study: guide/studies.md
      - Data quality: data-quality.md
      - Questionnaires: guide/questionnaires.md
      - The data in pandas or R: guide/export.md
      - Replay: guide/replay.md
      - Parameter sweeps: guide/sweeps.md
      - Every command: guide/commands.md
  - The model:
      - The plant and its signs: model.md
      - Simulated participants: participants.md
      - How the automation adapts: adaptation.md
  - The log format: log-format.md
  - Architecture: architecture.md
  - Security and limits: security.md
  - Results:
      - The paper, reproduced: results/paper.md
      - Participants who are not ideal: results/robustness.md
      - The choice of J_g: results/jg-choice.md
      - Speed: results/speed.md
      - The display's latency: results/display.md
  - Development: development.md
