site_name: vehjax
site_description: A JAX, differentiable, batched simulator of vehicle rigid-body ride dynamics
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Model files: model-files.md
  - Analysis: analysis.md
  - Simulation: simulation.md
  - The CabRide environments: environments.md
  - Training and evaluation: training.md
  - System identification: sysid.md
  - Performance: performance.md
  - Results: results.md
  - Equations of motion: eom.md
  - Paper notes: paper-notes.md
  - Changelog: changelog.md
  - API reference: api.md
markdown_extensions:
  - tables
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
extra_javascript:  # the math, rendered with no network (docs/katex/render.js)
  - katex/katex.min.js
  - katex/contrib/auto-render.min.js
  - katex/render.js
extra_css:
  - katex/katex.min.css
exclude_docs: |  # not pages: the API reference's Griffe extension, the benchmarks' scripts and results
  griffe_rest.py
  bench/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: sphinx
            extensions:
              - docs/griffe_rest.py:RestToMarkdown  # the docstrings' reST roles and math as Markdown
            show_root_heading: true
            heading_level: 2
