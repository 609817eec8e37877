$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  Per-scene `segmentation:` block (semval.segmentation.SegmentationConfig; the defaults
  here are the dataclass defaults). Either a network (`model`) labels the images, or
  `masks` imports label PNGs the user already has.
type: object
additionalProperties: false
x-feeds: [segment]
properties:
  model:
    x-feeds: [segment, validate, gate]
    description: >
      A preset name, or a mapping with `preset` plus any field to override (without
      `preset`, every required field). Relative paths are relative to the project root;
      without `path` the file is looked up in ../shared/models, then resources/models.
    default: cityscapes
    oneOf:
      - type: string
        enum: [cityscapes, ade20k]
      - type: object
        additionalProperties: false
        properties:
          preset: {type: string, enum: [cityscapes, ade20k]}
          name: {type: string}
          file: {type: string, description: "file name looked up when `path` is not set"}
          path: {type: string}
          sha256: {type: string, pattern: "^[0-9a-fA-F]{64}$"}
          input_name: {type: string}
          input_size:
            description: "[height, width] of the network input"
            type: array
            items: {type: integer, minimum: 1}
            minItems: 2
            maxItems: 2
          layout: {type: string, enum: [NHWC, NCHW]}
          dtype: {type: string, enum: [uint8, float32]}
          mean: {type: array, items: {type: number}, minItems: 3, maxItems: 3}
          std: {type: array, items: {type: number, exclusiveMinimum: 0}, minItems: 3, maxItems: 3}
          ids_output: {type: string, description: "output holding class ids [1,H,W]"}
          scores_output: {type: string, description: "output holding per-class scores"}
          classes:
            description: class names in output order
            type: array
            items: {type: string}
            minItems: 1
            maxItems: 255
  strategy:
    description: >
      stretch: resize to the network input; letterbox: keep aspect and pad; tile: keep
      aspect, short side at network size, overlapping windows along the long side.
    type: string
    enum: [stretch, letterbox, tile]
    default: tile
  scales:
    description: canvas multipliers averaged per pixel (multi-scale inference)
    type: array
    items: {type: number, exclusiveMinimum: 0}
    minItems: 1
    default: [1.0]
  flip:
    description: also run the horizontally flipped image and average the scores
    type: boolean
    default: false
  tile_overlap:
    description: minimum overlap of neighbouring windows, as a fraction of the window
    type: number
    minimum: 0
    exclusiveMaximum: 1
    default: 0.25
  upsample:
    description: how blended scores reach the image resolution before the argmax
    type: string
    enum: [bilinear, nearest]
    default: bilinear
  confidence:
    description: write confidence/{stem}.png where the network gives scores
    type: boolean
    default: true
  chunk_size:
    description: images per `segment` job
    type: integer
    minimum: 1
    default: 50
  masks:
    x-feeds: [segment, validate, gate]
    description: directory of label PNGs named like the images (switches off inference; not with `model`); a relative path is one of the folder Snakemake runs in
    type: [string, "null"]
    default: null
  classes:
    x-feeds: [segment, validate, gate]
    description: class names of the imported masks, a preset name or a list in id order
    oneOf:
      - type: string
        enum: [cityscapes, ade20k]
      - type: array
        items: {type: string}
        minItems: 1
        maxItems: 255
    default: cityscapes
  mapping:
    description: PNG id -> class id; when given it must list every id the masks use (255 stays unlabelled)
    type: [object, "null"]
    additionalProperties: {type: integer, minimum: 0, maximum: 255}
    default: null
  groups:
    x-feeds: [validate, gate]
    description: replaces the named class groups of the preset
    type: [object, "null"]
    additionalProperties: false
    properties:
      opaque: {type: array, items: {type: string}}
      transparent: {type: array, items: {type: string}}
      dynamic: {type: array, items: {type: string}}
      ground: {type: array, items: {type: string}}
    default: null
