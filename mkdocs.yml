# The documentation site: `make docs` serves it, `make test` builds it with --strict,
# so a broken link or image fails CI.
site_name: mddpg
site_description: An experiment runner and result database for DDPG, DDPG with parameter noise and Multi-DDPG with parameter noise.
docs_dir: docs
# Inside build/, which git ignores.
site_dir: build/site

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow

# docs/experiments is a link to the repository's experiments/ folder, so the pages show
# its figures where they live. Only its images belong to the site: the databases, the
# scripts and the reports' own Markdown stay out of it.
exclude_docs: |
  /experiments/**
  !/experiments/**/*.png

# Everything that can be checked is a warning, so `mkdocs build --strict` fails on it.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

nav:
  - Home: index.md
  - Using it:
      - Commands: commands.md
      - Settings: settings.md
      - Compare and statistics: compare.md
      - Figures: figures.md
      - The study file: study-file.md
      - Runs that survive: resume.md
      - The database: database.md
      - The live view: dashboard.md
      - TensorBoard: tensorboard.md
      - Policies to take elsewhere: policies.md
  - The algorithm: algorithm.md
  - Results:
      - The paper's claims: claims.md
      - Learning checks: learning.md
      - Speed: speed.md
