site_name: plasticity-backdoor
site_description: A JAX framework for plasticity interventions against backdoor threats in deep RL
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_if_no_docstring: false
            members_order: source
            heading_level: 2

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Guide:
      - Command line: cli.md
      - Python API: python-api.md
      - Studies and stores: studies.md
      - "Long studies: checkpoints, ledgers, preemption": long-studies.md
      - Report and claims: report.md
      - How verdicts are reached: verdicts.md
      - Attacks: attacks.md
      - Interventions: interventions.md
      - What is measured: metrics.md
      - TM-Post and the zoo: tm-post.md
      - Diagnosis and detection: diagnose-detect.md
  - Environments:
      - Environments and PPO: environments.md
      - Host environments: host-envs.md
      - Multi-agent (MPE): mpe.md
  - Reproducibility: reproducibility.md
  - Performance: performance.md
  - Benchmarks: benchmarks.md
  - Tests: testing.md
  - Architecture: architecture.md
  - Extending:
      - Extending (tested): extending.md
      - Add a task: extend/task.md
      - Add an attack: extend/attack.md
      - Add an intervention: extend/intervention.md
      - Add an env: extend/env.md
      - Add an algorithm: add-an-algorithm.md
  - API:
      - config: api/config.md
      - registry: api/registry.md
      - attacks: api/attacks.md
      - interventions: api/interventions.md
      - metrics: api/metrics.md
      - analysis: api/analysis.md
      - envs: api/envs.md
      - algos: api/algos.md
      - study: api/study.md
