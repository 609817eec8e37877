# A Brighton-sized video walk on the built-in square: 1,000 frames, the camera walking the ring
# ten times (3.6 degrees a frame, 100 frames a loop) with small steps and per-frame jitter, the
# walkers turning back so every loop meets them; sequential matching as for a video.
# bench/bench_scale.py runs this scene at 100, 300 and 1,000 frames (num_images and
# path_degrees scaled together). Every key and its default: workflow/schemas/config.schema.yaml.
scenes:
  walk:
    synthetic:
      num_images: 1000
      path_degrees: 3600.0
      width: 480
      height: 360
      supersample: 1
      people_turn_back: true
    max_image_size: 480
    matching: sequential
    overlap: 10
runs:
  seeds: [0]
  mappers: [incremental]
  repair: true
