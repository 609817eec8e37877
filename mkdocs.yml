# The documentation site: `make docs` builds it into .site/ (make test does too, strict, so a
# broken link or a page missing from the nav fails CI).
site_name: semval
docs_dir: docs
site_dir: .site
strict: true
theme: readthedocs
nav:
  - Home: index.md
  - User guide: guide.md
  - Configuration reference: configuration.md
  - Method: method.md
  - "Study: folds": folds.md
  - "Study: meshing": meshing.md
  - "Study: validators": validators.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
