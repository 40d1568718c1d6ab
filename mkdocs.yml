site_name: mspp_torchrl
site_description: MSPP (Multi-Step Pruning Policy) as TorchRL components
repo_name: mspp_torchrl
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
markdown_extensions:
  - admonition
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - tables
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Install: install.md
  - Guides:
      - Pruning agents: guides/pruning_agents.md
      - The MSPP planner: guides/planner.md
      - Presets and configuration: guides/presets.md
      - Run outputs, checkpoints and resume: guides/outputs.md
      - Performance, precision and compile: guides/performance.md
      - Parallel and distributed collection: guides/distributed.md
      - Pruning policy theory (tabular): guides/tabular.md
      - MSPP in your TorchRL pipeline: guides/compose.md
      - "Diagnostics: take learning apart": guides/diagnostics.md
      - How the paper maps to the code: guides/paper_map.md
      - "Architecture: where each idea lives": guides/architecture.md
      - Examples: guides/examples.md
  - "Results: MSPP vs Dreamer vs PlaNet": results.md
  - Deviations from the paper: deviations.md
  - API reference:
      - mspp_torchrl.envs: api/envs.md
      - mspp_torchrl.replay: api/replay.md
      - mspp_torchrl.world_model: api/world_model.md
      - mspp_torchrl.functional: api/functional.md
      - mspp_torchrl.transforms: api/transforms.md
      - mspp_torchrl.objectives: api/objectives.md
      - mspp_torchrl.planners: api/planners.md
      - mspp_torchrl.precision: api/precision.md
      - mspp_torchrl.policy: api/policy.md
      - mspp_torchrl.pipeline: api/pipeline.md
      - mspp_torchrl.runs: api/runs.md
      - mspp_torchrl.episodes: api/episodes.md
      - mspp_torchrl.diagnostics: api/diagnostics.md
      - mspp_torchrl.collect: api/collect.md
      - mspp_torchrl.tabular: api/tabular.md
      - mspp_torchrl.reporting: api/reporting.md
