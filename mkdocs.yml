site_name: laplace_toolkit
site_description: Laplace-approximation posteriors for any trained PyTorch regressor
docs_dir: docs
strict: true
nav:
  - Overview: index.md
  - Architecture: architecture.md
  - API reference (from the docstrings): reference.md
  - API guide: api.md
  - Curvature: curvature.md
  - Extending (your own layer): extending.md
  - Tuning and the measured defaults: tuning.md
  - Metrics and plots: metrics.md
  - Benchmarks: benchmarks.md
  - VIO showcase: vio.md
  - "VIO: earlier releases": vio-history.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            members_order: source
validation:
  links:
    not_found: warn
    anchors: warn
