# koop's documentation site: `mkdocs build --strict` (tests/test_docs.py builds it; `mkdocs serve` to read it).
# Why MkDocs with Material and mkdocstrings: the docs were Markdown already, so the pages stay plain Markdown
# that also reads on a repository browser; mkdocstrings' Python handler reads the docstrings statically with
# griffe, so building the API page imports neither Taichi nor torch; and --strict turns every broken link,
# missing anchor target and page left out of `nav` into a failed build. The command reference is generated
# from the Typer app by the hook koop/cli_reference.py (each `<!-- koop-cli NAME -->` line), not written twice.
site_name: koop
site_description: Simulate, learn and control unsteady cylinder flow (Morton et al., NeurIPS 2018)
docs_dir: docs
site_dir: site
exclude_docs: |
  scripts/
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
hooks:
  - koop/cli_reference.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            members: false
markdown_extensions:
  - tables
  - attr_list
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorial: tutorial.md
  - Guide:
      - The method: method.md
      - Results: results.md
      - Data and campaigns: data.md
      - Learning and evaluation: learning.md
      - Control: control.md
      - Control from probes: probes.md
      - The solver: solver.md
      - Validation: validation.md
      - Robustness: robustness.md
      - Scaling out: scaling.md
      - Reinforcement learning: rl.md
  - Reference:
      - Commands: reference/cli/index.md
      - koop demo: reference/cli/demo.md
      - koop validate: reference/cli/validate.md
      - koop sim: reference/cli/sim.md
      - koop campaign: reference/cli/campaign.md
      - koop show: reference/cli/show.md
      - koop train: reference/cli/train.md
      - koop evaluate: reference/cli/evaluate.md
      - koop mpc: reference/cli/mpc.md
      - koop pcontrol: reference/cli/pcontrol.md
      - koop study: reference/cli/study.md
      - koop lqg: reference/cli/lqg.md
      - koop bench: reference/cli/bench.md
      - Python API: reference/api.md
  - Lab notes:
      - notes/index.md
      - 2026-12-15: notes/2026-12-15.md
      - 2026-12-17: notes/2026-12-17.md
      - 2026-12-19: notes/2026-12-19.md
      - 2026-12-20: notes/2026-12-20.md
      - 2026-12-22: notes/2026-12-22.md
      - 2026-12-23: notes/2026-12-23.md
      - 2026-12-24: notes/2026-12-24.md
      - Probe measurements: notes/probe-measurements.md
      - Control measurements: notes/control-measurements.md
      - Learning measurements: notes/learning-measurements.md
      - Earlier demos: notes/demo-history.md
      - Test times: notes/test-times.md
      - The README before the guide: notes/readme-2026-12-23.md
