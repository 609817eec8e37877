# CamVid 0016E5: 101 street frames (480x360, ~15 fps) from a car; labels in ../shared.
# Street scene -> the Cityscapes network (its default strategy is the benchmark's best).
scenes:
  camvid:
    images: ../shared/data/camvid-0016E5/images
    camera_model: SIMPLE_RADIAL
    max_image_size: 480
    matching: sequential
    overlap: 10
    segmentation:
      model: cityscapes
      strategy: tile
      chunk_size: 50
runs:
  seeds: [0, 1]
  mappers: [incremental, global]
