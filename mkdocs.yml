site_name: mmprl-rl
site_description: Map-based Multi-Policy Reinforcement Learning on TorchRL, dm_control and GPyTorch
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Domains:
      - The domain contract: domains.md
      - Walker2D: walker2d.md
      - Hexapod: hexapod.md
  - The map (archive): archive.md
  - The map report (browser): map_report.md
  - DDPG agents: agents.md
  - Map creation: map_creation.md
  - M-BOA adaptation: adaptation.md
  - On a real robot: real_robot.md
  - Baselines: baselines.md
  - Examples: examples.md
  - "Design: architecture and decisions": design.md
  - Results: results.md
  - Experiment history: history.md
  - Failure behaviour: failures.md
  - Checkpoint bytes: checkpoints.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
