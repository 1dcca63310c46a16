site_name: nmpcgen
site_description: Compile trained residual networks into embedded real-time-iteration NMPC solvers in C
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
theme:
  name: mkdocs
nav:
  - Overview: index.md
  - Design: design.md
  - Getting started: getting-started.md
  - Config reference: config.md
  - Constraints: constraints.md
  - Command line: cli.md
  - Python API: python-api.md
  - C API: c-api.md
  - Deployment: deployment.md
  - Robust closed loop: robust.md
  - Experiments: experiments.md
  - The lab: lab.md
  - Benchmarks: benchmarks.md
  - Changelog: changelog.md
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 3
            filters: ["!^_"]
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
