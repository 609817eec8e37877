# Sceaux castle: 11 photos (2832x2128) of a facade with repeated windows.
# ADE20K has a windowpane class (transparent group), which a facade needs.
scenes:
  sceaux:
    images: ../shared/data/sceaux-castle/images
    camera_model: SIMPLE_RADIAL
    max_image_size: 1600
    matching: exhaustive
    segmentation:
      model: ade20k
      strategy: tile
      chunk_size: 50
runs:
  seeds: [0, 1]
  mappers: [incremental, global]
