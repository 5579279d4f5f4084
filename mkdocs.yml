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
extra_css:
  - stylesheets/extra.css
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
      - "Use G3T in your own policy": own_g3t.md
      - Fusion: fusion.md
      - Geometry adapters: geometry.md
      - Depth probe, scenes, kinematics: depth.md
      - Checkpoints: checkpoints.md
      - "Tutorial: the Meta-World policy": policy.md
      - "Speed of the Meta-World policy": speed.md
      - "The paper's backbones": backbones.md
      - LeRobot data sets: lerobot.md
      - LIBERO: libero.md
  - "The paper's claims": claims.md
  - Results: results.md
  - API:
      - aml:
          - api/aml/index.md
          - "Flow-matching math": api/aml/flow-matching-math.md
          - "Samplers": api/aml/samplers.md
          - "Action expert": api/aml/action-expert.md
          - "Head": api/aml/head.md
      - g3t:
          - api/g3t/index.md
          - "Model": api/g3t/model.md
          - "Options": api/g3t/options.md
          - "The three stages": api/g3t/the-three-stages.md
          - "Ablation fusers": api/g3t/ablation-fusers.md
          - "Building blocks": api/g3t/building-blocks.md
          - "Gate-map picture": api/g3t/gate-map-picture.md
      - fusion:
          - api/fusion/index.md
          - "Cross-attention fusion": api/fusion/cross-attention-fusion.md
          - "Baselines": api/fusion/baselines.md
          - "VLM features": api/fusion/vlm-features.md
      - geometry:
          - api/geometry/index.md
          - "Layers": api/geometry/layers.md
          - "Files": api/geometry/files.md
          - "Adapters": api/geometry/adapters.md
      - geometry (depth, scenes, kinematics):
          - api/depth/index.md
          - "DPT head": api/depth/dpt-head.md
          - "Depth metrics": api/depth/depth-metrics.md
          - "Scenes": api/depth/scenes.md
          - "Kinematics": api/depth/kinematics.md
      - examples:
          - api/examples/index.md
          - "Policy": api/examples/policy.md
          - "Data sets": api/examples/data-sets.md
          - "Training": api/examples/training.md
          - "Simulators": api/examples/simulators.md
          - "Meta-World and its evaluation": api/examples/meta-world-and-its-evaluation.md
          - "The main job": api/examples/the-main-job.md
          - "Tables": api/examples/tables.md
          - "Devices": api/examples/devices.md
          - "LeRobot data sets": api/examples/lerobot-data-sets.md
          - "LIBERO and its evaluation": api/examples/libero-and-its-evaluation.md
