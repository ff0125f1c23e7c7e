# The docs site: `mkdocs build --strict` (tests/test_docs.py builds it into a temporary folder;
# `.venv/bin/mkdocs serve` to read it locally). The API pages are made by mkdocstrings from
# each package's public surface (`__all__`), read statically by griffe (nothing is imported).
site_name: emu
site_description: Behavioural cloning for driving the Emu robot over rough terrain, on MuJoCo / MJX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
  navigation_depth: 3

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
      # GitHub's anchors, so a link to docs/x.md#section works on the site and in the repository
      slugify: !!python/object/apply:pymdownx.slugs.slugify
        kwds:
          case: lower
  - tables
  - fenced_code
  - admonition

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [., cloning/deploy/runtime_template]
          options:
            docstring_style: null
            filters: public
            show_if_no_docstring: true
            show_submodules: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Design: design.md
  - Extending: extending.md
  - Stages:
      - Instructor: instructor.md
      - Features: features.md
      - Cloning: cloning.md
      - J48: j48.md
      - Console: console.md
      - System identification: sysid.md
  - Results: results.md
  - Benchmarks: benchmarks.md
  - Decisions: decisions.md
  - Reliability: reliability.md
  - API:
      - emu_mjx: api/emu_mjx.md
      - search: api/search.md
      - cloning: api/cloning.md
      - cloning.core: api/cloning.core.md
      - cloning.learn: api/cloning.learn.md
      - cloning.deploy: api/cloning.deploy.md
      - cloning.evaluate: api/cloning.evaluate.md
      - cloning.console: api/cloning.console.md
      - cloning.app: api/cloning.app.md
      - emu_controller: api/emu_controller.md
