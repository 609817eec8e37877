# Default run: the built-in synthetic doppelganger square, 2 seeds x 2 mappers = 4 runs.
# Every key and its default is documented in workflow/schemas/config.schema.yaml.
scenes:
  square:
    synthetic:
      size: 20.0
      duplicate_facades: true
      distinguishing_objects: 2
      num_images: 36
      width: 640
      height: 480
    max_image_size: 640
    matching: exhaustive
runs:
  seeds: [0, 1]
  mappers: [incremental, global]
# The demo meshes every run (off by default for its cost; docs/meshing.md).
meshing:
  enabled: true
