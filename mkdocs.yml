site_name: aml-g3t
site_description: Multi-view latent priors and action-manifold learning for robot policies
repo_name: aml-g3t
strict: true
validation:
  anchors: warn
# The study tables under results/ are included into the guides (pymdownx.snippets), not pages.
exclude_docs: |
  results/**/*.md
theme:
  name: material
  font: false
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-mml-chtml.js
hooks:
  - scripts/docs_hooks.py
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - scripts/griffe_roles.py:SphinxRoles
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            separate_signature: true
            show_signature_annotations: true
nav:
  - Home: index.md
  - Changes: changelog.md
  - Guides:
      - AML action head: aml.md
      - "Use AMLHead in your own policy": own_policy.md
      - Real-time chunking: realtime.md
      - G3T: g3t.md
      - Fusion: fusion.md
      - Geometry adapters: geometry.md
      - Depth probe, scenes, kinematics: depth.md
      - Checkpoints: checkpoints.md
      - "Tutorial: the Meta-World policy": policy.md
      - "Speed of the Meta-World policy": speed.md
      - LeRobot data sets: lerobot.md
      - LIBERO: libero.md
  - "The paper's claims": claims.md
  - Results: results.md
  - API:
      - aml: api/aml.md
      - g3t: api/g3t.md
      - fusion: api/fusion.md
      - geometry: api/geometry.md
      - geometry (depth, scenes, kinematics): api/depth.md
      - examples: api/examples.md
