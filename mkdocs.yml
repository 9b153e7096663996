site_name: facexfer
site_description: Give any 3D face mesh a full set of facial expressions, automatically.
docs_dir: docs
site_dir: build/site
strict: true
nav:
  - Getting started: index.md
  - Command line: cli.md
  - Python API: api.md
  - The method: method.md
  - Benchmarks: benchmarks.md
  - Data and licenses: data.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 3
            members_order: source
