# Strecha fountain-p11: fountain and wall, 11 photos (3072x2048) with ground-truth cameras.
# Buildings and windows -> ADE20K; tiling keeps detail at this resolution.
scenes:
  strecha-fountain:
    images: ../shared/data/strecha-fountain-p11/images
    ground_truth: ../shared/data/strecha-fountain-p11/gt_dense_cameras
    camera_model: PINHOLE
    max_image_size: 1600
    matching: exhaustive
    segmentation:
      model: ade20k
      strategy: tile
      chunk_size: 50
runs:
  seeds: [0, 1]
  mappers: [incremental, global]
