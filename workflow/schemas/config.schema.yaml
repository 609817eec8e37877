$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  Configuration of the semval workflow (config/config.yaml). Validated at start; defaults
  live here. A typo or a wrong type stops the run with a message naming the key.
  `x-feeds` names the rules whose params carry a key (a key without it takes its block's):
  changing it reruns those rules and what follows them, and nothing else but the provenance
  record and the two tables that embed it (tests/test_reruns.py checks each key).
type: object
additionalProperties: false
required: [scenes]
properties:
  scenes:
    description: scene name -> one source (images, video or synthetic) and its settings
    type: object
    minProperties: 1
    propertyNames:
      description: scene names become folder names, so they are plain names
      pattern: "^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
      not: {pattern: "\\.\\."}
    additionalProperties: {$ref: "#/$defs/scene"}
  runs:
    x-feeds: [compare_runs]
    type: object
    additionalProperties: false
    default: {}
    properties:
      seeds:
        description: one mapping run per seed and mapper; run id {mapper}-seed{N}
        type: array
        items: {type: integer, minimum: 0}
        minItems: 1
        uniqueItems: true
        default: [0, 1]
      mappers:
        description: COLMAP's incremental mapper, its global mapper, or both (one run each per seed)
        type: array
        items: {type: string, enum: [incremental, global]}
        minItems: 1
        uniqueItems: true
        default: [incremental, global]
      gating:
        description: >
          mapping variants: none maps the scene's database, semantic its gated copy
          (database-semantic.db); a gated run's id ends in -semantic
        type: array
        items: {type: string, enum: [none, semantic]}
        minItems: 1
        uniqueItems: true
        default: [none]
      repair:
        description: >
          also make, for every run, a run {run}-repaired from a copy of its database without the
          verified pairs its registration verdict blames: the raw model refined under the
          verdict's corrections, or else mapped again with the same mapper and seed (the repair:
          block); a run whose verdict finds one consistent image group is copied (docs/folds.md)
        type: boolean
        default: true
  mapping:
    x-feeds: [reconstruct, repair]
    description: >
      when a run counts as partial, the incremental mapper's second try and the global
      mapper's further seeds. Measured on CamVid
      0016E5 (every 4th frame: a 26-frame street walk, sequential matching), COLMAP's default
      initialisation registered 2 and 0 images (seeds 0 and 1: "no good initial image pair");
      with the relaxed values below, 26 of 26 (docs/guide.md, Configuration)
    type: object
    additionalProperties: false
    default: {}
    properties:
      min_registered_fraction:
        description: >
          a run that registers fewer than this share of the scene's images is status partial
          (the reason says how many), and an incremental run first retries with relaxed
          initialisation
        type: number
        minimum: 0
        maximum: 1
        default: 0.5
      retry_init_min_tri_angle:
        description: degrees; COLMAP's init_min_tri_angle for the retry (its default 16)
        type: number
        exclusiveMinimum: 0
        default: 4.0
      retry_init_min_num_inliers:
        description: COLMAP's init_min_num_inliers for the retry (its default 100)
        type: integer
        minimum: 1
        default: 30
      retry_abs_pose_min_num_inliers:
        description: COLMAP's abs_pose_min_num_inliers for the retry (its default 30)
        type: integer
        minimum: 1
        default: 15
      retry_init_max_forward_motion:
        description: COLMAP's init_max_forward_motion for the retry (its default 0.95); near 1 accepts a forward walk's pairs
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.99
      global_retry_seeds:
        description: >
          a global run that registers fewer than min_registered_fraction of the images maps
          again with up to this many seeds derived from its own (seed + 1000, + 2000, ...),
          stopping at the first that registers enough, and keeps the largest model;
          reconstruction.json says which seed made it (model_seed) and what each registered.
          Global mapping hangs on its seed: on a 60-frame street video one seed registered
          60 of 60 images, others none. 0: no retry
        type: integer
        minimum: 0
        default: 2
  gating:
    x-feeds: [gate]
    description: semantic match gating before mapping (runs.gating semantic)
    type: object
    additionalProperties: false
    default: {}
    properties:
      mode:
        description: >
          exact: both keypoints' classes equal; group: same class group (opaque,
          transparent, ground, ...); matches on dynamic classes are always dropped
        type: string
        enum: [exact, group]
        default: exact
      min_num_inliers:
        description: pairs left with fewer inliers are dropped; null = COLMAP's minimum (15)
        type: [integer, "null"]
        minimum: 1
        default: null
  validation:
    x-feeds: [validate]
    type: object
    additionalProperties: false
    default: {}
    properties:
      min_track_length:
        description: points left with fewer observations after consistency are dropped
        type: integer
        minimum: 2
        default: 2
      occlusion_tolerance_fraction:
        description: >
          an opaque surface occludes an observation only if the camera-to-point ray meets it
          farther than this from the point, as a fraction of the run's median camera-to-point
          distance (surfaces fitted to a sparse cloud have a thickness); the reprojection check
          uses the same rule to decide which images can see a point. The seed's 0.02
          removed 13-30% of the points of correct real runs (Strecha); see docs/method.md, Validation
        type: number
        exclusiveMinimum: 0
        maximum: 0.5
        default: 0.05
      reprojection_point_threshold:
        description: >
          a point is flagged by the reprojection check when more than this share of the
          images that should see it show a conflicting class there
        type: number
        minimum: 0
        maximum: 1
        default: 0.5
      reprojection_neighbourhood_fraction:
        description: >
          the reprojection check asks an image only about the points near what it observes:
          those in the grid cells (of this many median camera-to-point distances) next to the
          cells of its own observed points, so its cost grows with what each image sees, not
          with images x points. On the demo's 8 runs every point an image could see lay
          within 0.79 median distances of one it observes, and 1.0 gives the same tables as
          projecting every point into every image; a larger value asks about points farther
          off (a distant landmark no feature of the image is on), at more cost
        type: number
        exclusiveMinimum: 0
        default: 1.0
      outlier_z:
        description: >
          an image is an outlier (suspected mis-registration) when the robust z-score of its
          reprojection conflict score exceeds this
        type: number
        exclusiveMinimum: 0
        default: 3.5
      occlusion_min_fraction:
        description: >
          flag a point as occluded only when at least this share of its observations are;
          null (the seed's rule) flags a point with any occluded observation. With the 0.05
          tolerance (cells 0.05, no carving), 0.5 removed 1-8% of the points of correct real
          runs (Strecha) instead of 13-30%; see docs/method.md, Validation
        type: [number, "null"]
        minimum: 0
        maximum: 1
        default: 0.5
      occlusion_min_support:
        description: >
          space carving of the fitted surfaces: a surface cell occludes only where it was seen
          as surface (observations of points on it) at least this many times per observation
          ray that crossed it to a point behind; a cell crossed ten times more often than seen
          is a recess, doorway or gap the cameras looked through. null: no carving (the planes
          as fitted). Measured with bench/bench_precision.py (docs/method.md, Validation)
        type: [number, "null"]
        minimum: 0
        default: 0.1
      label_boundary_fraction:
        description: >
          an observation's label is evidence (votes, can contradict, counts in the reprojection
          check) only when its keypoint is at least this far from a pixel of another class
          group, as a fraction of the image's longer side (about 16 px at 1,600 px):
          segmentation is least reliable at class edges, where keypoints lie. 0: every label
          votes; see docs/method.md, Validation
        type: number
        minimum: 0
        maximum: 0.5
        default: 0.01
      sky_min_triangulation_deg:
        description: >
          sky is dynamic (motion removal drops the point) only at infinity: a point whose
          widest angle between two of its observation rays is at least this (degrees) is at a
          finite depth, so its sky label is a segmentation error (roof lines, chimneys,
          finials) and it is kept. COLMAP's mapper itself keeps no point under 1.5 degrees.
          null: the seed's rule, every sky point is removed; docs/method.md, Validation
        type: [number, "null"]
        minimum: 0
        default: 2.0
      surface_cell_fraction:
        description: >
          side of the occupancy cells that bound each fitted plane, as a fraction of the median
          camera-to-point distance; larger cells span recesses and gaps the cameras saw through
          (0.05 with carving removed 0.5-2.5% of the Strecha examples' good points, 0.025 at most
          0.18%) but close more holes in sparse walls (fold recall on the square 0.25-0.32
          instead of 0.22-0.27); docs/method.md, Validation
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.025
  registration:
    x-feeds: [registration, repair]
    description: >
      the per-image registration verdict of every run (folds) and the repair it drives
      (docs/folds.md). Measured on 26 folded and correct synthetic runs, the pooled verdict did
      not change for any of min_agree 0.3-0.7, min_inliers 15-60, epipolar_px 2-8,
      sequence_window 2-5, group_tolerance 0.05-0.2, group_rotation_deg 10-20
      (bench/fold_verdict_sensitivity.py); group_rotation_deg 5 lost precision and recall
    type: object
    additionalProperties: false
    default: {}
    properties:
      epipolar_px:
        description: >
          an inlier match agrees with the model when its Sampson error under the model's
          relative pose is below this (pixels; COLMAP's own two-view verification threshold)
        type: number
        exclusiveMinimum: 0
        default: 4.0
      min_agree:
        description: >
          a verified pair is contradicted by the model when fewer of its inlier matches agree;
          the share is bimodal (near 1 or near 0), so the value is not critical
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 1
        default: 0.5
      min_inliers:
        x-feeds: [capture_order, registration, repair]
        description: pairs with fewer verified inliers are not judged (twice COLMAP's minimum of 15)
        type: integer
        minimum: 1
        default: 30
      ordered_fraction:
        x-feeds: [capture_order, registration, repair]
        description: >
          a capture order (video, sequential matching, EXIF times or names; the scene's
          `order:`) is used only when at least this share of consecutive names are strong
          verified pairs: a sequence without links cannot carry the verdict
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.8
      order_free:
        description: >
          without capture order (order none: a photo collection), form image groups on a
          maximum spanning forest of the strong verified pairs the model places right (by
          inliers), as on a sequence, that never joins two parts holding a conflicting pair
          of images (views of one spot of the model that share almost none of its points);
          corrections across the contradicted pairs that straddle the parts' bridges, and a
          repair by refinement only, kept when it also holds fewer conflicting pairs. On the
          shuffled real sets it finds and repairs books' folds and cereal's incremental one
          (order rho 0.26 -> 0.84, 0.35 -> 0.68); the other shuffled repairs are rejected, and the correct
          scenes (Strecha, Sceaux, CamVid, shuffled) get no suspect. Where copied facades are
          all the photos see, the matches support a fold better than the truth
          (bench/truth_evidence.py): on shuffled synthetic squares its precision is 0.75 and
          recall 0.45, and 1 of 14 repaired squares came out one camera worse (docs/folds.md,
          Without capture order). false: a photo collection gets one group and no verdict
        type: boolean
        default: true
      conflict_min_visible:
        x-feeds: [registration, repair]
        description: >
          without capture order, two images conflict when the model shows each at least this
          many of the other's points (in front, in frame, seen as it sees them) ...
          (semval/registration/order_free.py; docs/folds.md, Without capture order)
        type: integer
        minimum: 1
        default: 30
      conflict_max_shared:
        x-feeds: [registration, repair]
        description: >
          ... and they share fewer of their points than this share of those: a fold lays two
          places onto one, and each side's own structure there is never seen by the other.
          On every correct scene here (Strecha, Sceaux, CamVid 0016E5, synthetic squares and
          streets with distinct facades) the pairs with 30 or more visible points shared at
          least 0.117 of them (CamVid's forward walk; 0.18-0.33 elsewhere); the folded real
          runs had 6-33 pairs under 0.02. With 0.1 the suspects were the same on the real
          sets but for cereal's global run (5 more), and the pooled precision on the shuffled
          synthetic runs was 0.68 against 0.75 (docs/folds.md)
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.05
      conflict_max_angle_deg:
        x-feeds: [registration, repair]
        description: >
          a point of one image counts as visible to the other when the rays of the two meet at
          it within this angle ...
        type: number
        exclusiveMinimum: 0
        maximum: 90
        default: 30.0
      conflict_depth_ratio:
        x-feeds: [registration, repair]
        description: >
          ... and its depths from the two are within this ratio either way (views under which
          SIFT matches the same spot)
        type: number
        minimum: 1
        default: 2.0
      order_window:
        x-feeds: [capture_order, registration, repair]
        description: >
          capture order from the names: an image's strongest verified partners (by inliers)
          count as name neighbours when they lie within this many names of it. 1 (the next
          and previous name) separated every ordered set here from its shuffled copy, the
          8-photo Strecha set included (p 0.001; with 3, p 0.011: the window spans most of it)
        type: integer
        minimum: 1
        default: 1
      order_partners:
        x-feeds: [capture_order, registration, repair]
        description: ... asked of each image's this many strongest partners
        type: integer
        minimum: 1
        default: 2
      order_permutations:
        x-feeds: [capture_order, registration, repair]
        description: >
          ... and the share that do is compared with the same share under this many random
          name orders of the same match graph (seeded, so the decision is reproducible)
        type: integer
        minimum: 10
        default: 1000
      order_significance:
        x-feeds: [capture_order, registration, repair]
        description: >
          ... and the names are in capture order when at most this share of the random orders
          reach it (a permutation test's p). With exhaustive matching on a small set nearly
          every pair is verified, so verified consecutive pairs alone say nothing about order
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.01
      sequence_window:
        description: frames at most this far apart in capture order are taken as true neighbours
        type: integer
        minimum: 1
        default: 3
      group_tolerance:
        description: >
          two image segments are one group when the correction between them moves camera
          centres less than this fraction of the robust camera extent
        type: number
        exclusiveMinimum: 0
        default: 0.1
      group_rotation_deg:
        description: ... and rotates them less than this (degrees)
        type: number
        exclusiveMinimum: 0
        default: 10.0
      loop_tolerance:
        description: >
          a verified pair consistent with the model between two segments that are not
          sequence neighbours (a loop closure) joins them only when their corrections move
          camera centres less than this fraction of the robust camera extent: chained
          corrections drift over many junctions, but a street folded along its walk is shifted
          by whole repeats of its facades (on the synthetic street collapsed onto one repeat,
          0.77 of the extent), and its doppelganger pairs look like loop closures
        type: number
        exclusiveMinimum: 0
        default: 0.3
      min_correspondences:
        description: 3D-3D correspondences (or PnP inliers) needed to estimate a correction
        type: integer
        minimum: 3
        default: 8
      sim3_tolerance:
        description: RANSAC threshold of a correction, as a fraction of the robust point extent
        type: number
        exclusiveMinimum: 0
        default: 0.01
      image_contradicted:
        description: >
          a segment whose correction cannot be estimated stands apart only when at least this
          share of its cross-segment inlier mass is contradicted (else the cut is spurious)
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.5
      loop_pairs_per_image:
        description: >
          the repair lists, per image, up to this many never-matched images that the
          corrected model places as its verified pairs are placed (a walk's passes of one
          place, which sequential matching never pairs), and matches them where the
          refinement without them fails its check or still has suspects, and for a
          re-mapping; 0 lists none
        type: integer
        minimum: 0
        default: 10
      loop_pair_quantile:
        description: >
          ... where "placed as its verified pairs are" means a baseline and a viewing angle
          within this quantile of the verified pairs' own under the corrected model
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.9
  repair:
    x-feeds: [repair]
    description: >
      how a folded run is repaired (docs/folds.md): the raw model refined under the verdict's
      corrections (each group moved by its own, the points triangulated again from the kept
      matches, bundle adjustment), and a mapping from scratch only where the refined model is
      not better by the verdict. On the synthetic squares and streets the refinement placed
      every camera where a re-mapping left the streets folded, at a fraction of its time
    type: object
    additionalProperties: false
    default: {}
    properties:
      max_correction_scale:
        description: >
          a group whose correction scales it by more than this either way is not moved but
          registered again from the rest: a fold moves a group rigidly (every correction of a
          fold here scaled by 0.90-1.01), and a group the mapper collapsed (a synthetic street's
          global run needed 4,421) has no geometry left to move
        type: number
        minimum: 1
        default: 2.0
      refine:
        description: >
          try the refinement before a re-mapping; false: re-map every folded run from scratch
          (the repair before refinement existed)
        type: boolean
        default: true
      refine_rounds:
        description: >
          at most this many rounds of COLMAP's global refinement (bundle adjustment, tracks
          completed and merged, points filtered): its own count (ba_global_max_refinements)
        type: integer
        minimum: 1
        default: 5
      refine_iterations:
        description: >
          solver iterations of each round's bundle adjustment: the rounds converge together,
          so each need not (the mapper's global adjustment takes 50). 10 per round give the
          repaired cameras of the demo square and of the 300- and 1,000-frame walks the errors
          25 gave, at about half the adjustment's cost; 5 leave the 300-frame walk's a sixth
          larger, and 3 rounds instead of 5 leave one demo run's 8 times larger (docs/folds.md)
        type: integer
        minimum: 1
        default: 10
      max_refinement_change:
        description: >
          the refinement stops when fewer than this share of the observations changed in a
          round (COLMAP's ba_global_max_refinement_change)
        type: number
        exclusiveMinimum: 0
        default: 0.0005
      passes:
        description: >
          at most this many passes of the repair: while the kept model's own verdict still
          suspects images, it is judged on the scene's database and repaired again, and kept
          only when the verdict finds it better than the last pass. A pass costs a refinement
          and is made only where suspects are left: a cereal box's global run, half mended by
          one pass (its first frames in five groups; order rho 0.13 -> 0.38), was mended by the
          second (0.69, as its incremental run in one pass). A re-mapping waits for the last
          pass, or for a pass whose refinement is not better. 1: one pass, as before
        type: integer
        minimum: 1
        default: 3
  evaluation:
    x-feeds: [compare_runs]
    description: scoring against ground truth (scenes with `ground_truth:` or `synthetic:`)
    type: object
    additionalProperties: false
    default: {}
    properties:
      threshold_fraction:
        x-feeds: [score_run, registration, mesh, compare_runs]
        description: >
          an image is within the threshold when its camera centre, after a RANSAC similarity
          alignment to GT, is closer to its GT centre than this fraction of the GT camera
          extent (gt_fraction_within); also the RANSAC inlier threshold of run-to-run alignment
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.05
      max_reprojection_error:
        x-feeds: [score_run]
        description: >
          a 3D point is GT-erroneous when its track, triangulated with the GT cameras, has a
          larger reprojection error than this (pixels) in one of its GT images
        type: number
        exclusiveMinimum: 0
        default: 4.0
      gt_best_tolerance:
        description: >
          the ranking's top run counts as the GT-best when its gt_fraction_within is at most this
          below the best run's (several runs placing every camera right are a tie, not a miss)
        type: number
        minimum: 0
        maximum: 1
        default: 0.01
      score_tie_tolerance:
        description: >
          runs whose GT-free ranking scores differ by at most this share a rank (a tie): on
          correct runs of one scene the validators' flags differ by a few tenths of a percent,
          which says nothing about which run is better
        type: number
        minimum: 0
        maximum: 1
        default: 0.01
  meshing:
    x-feeds: [mesh]
    description: >
      the `mesh` rule: a Poisson and a Delaunay surface of every run's raw and validated points
      (runs/{run}/mesh/{stage}-{mesher}.ply), scored in runs/{run}/mesh.parquet against the
      observation rays and, on synthetic scenes, the GT mesh (docs/meshing.md). Lengths are in
      median point spacings of the stage's cloud, so one setting serves every scale
    type: object
    additionalProperties: false
    default: {}
    properties:
      enabled:
        x-feeds: [statistics]
        description: >
          mesh every run (adds the mesh rule and its table to the statistics and report). Off
          unless asked for: on make demo it added 36% to the wall time (docs/meshing.md, Cost);
          the demo's config/config.yaml turns it on
        type: boolean
        default: false
      normal_neighbours:
        description: >
          points each normal is fitted to (Poisson); every normal is turned to face the images
          that observe its point
        type: integer
        minimum: 3
        default: 20
      poisson_cell_spacings:
        description: >
          width of Poisson's finest octree cell, in median point spacings (a width, not a depth:
          a depth follows the bounding box, which one far outlier doubles)
        type: number
        exclusiveMinimum: 0
        default: 2.0
      poisson_trim_spacings:
        description: >
          Poisson closes a watertight surface over unseen space; its vertices farther than this
          from every point (median point spacings) are cut
        type: number
        exclusiveMinimum: 0
        default: 4.0
      delaunay_max_edge_spacings:
        description: >
          Delaunay surface faces with an edge longer than this (median point spacings) are cut:
          slivers across space no ray reached
        type: number
        exclusiveMinimum: 0
        default: 25.0
      samples:
        description: >
          surface samples per mesh (and of the GT mesh) for the GT scores; seeded, so a mesh
          always gets the same score (50,000 put the F-score within about 0.005)
        type: integer
        minimum: 1000
        default: 50000
  dense:
    x-feeds: [dense]
    description: >
      the `dense` rule: COLMAP's dense MVS of every run (undistortion, PatchMatch stereo,
      fusion) into runs/{run}/fused/, which the mesh rule meshes as a third stage, `fused`.
      PatchMatch needs CUDA: install envs/requirements-cuda.txt on a GPU machine (the SLURM
      profile shows how to ask for a GPU)
    type: object
    additionalProperties: false
    default: {}
    properties:
      mode:
        description: >
          auto runs it where pycolmap reports CUDA and otherwise says in one line that it is
          skipped; always plans it (a job without CUDA fails with one line naming the fix);
          never does not
        type: string
        enum: [auto, always, never]
        default: auto
      max_image_size:
        description: longer image side for undistortion and PatchMatch (0 keeps the ingested size)
        type: integer
        minimum: 0
        default: 1600
      geom_consistency:
        description: PatchMatch's geometric consistency pass (and fusion of its depth maps)
        type: boolean
        default: true
  features:
    x-feeds: []
    description: >
      feature extraction in `extract_features` jobs of one thread each (in parallel across
      --cores, or as separate SLURM jobs), merged into the scene's database in image order:
      the database is identical for any chunk size and thread count
    type: object
    additionalProperties: false
    default: {}
    properties:
      chunk_size:
        description: >
          images per `extract_features` job: ceil(images / chunk_size) jobs of nearly equal
          size (images dealt to them round-robin by name), planned from the image count known
          before ingest
        type: integer
        minimum: 1
        default: 25
  threads:
    x-feeds: []
    description: threads of the heavy stages (Snakemake caps them at --cores)
    type: object
    additionalProperties: false
    default: {}
    properties:
      features:
        description: >
          matching processes of the `features` job, each matching a contiguous block of
          COLMAP's pair list on one thread (extraction runs in `extract_features` jobs of one
          thread each; see features.chunk_size). The database is the same match for match for
          any count (docs/guide.md, Checking a rerun); 2 matched 1.04-1.35x faster than 1 here
          (bench_features, bench_scale --matching-threads-at), as one process already keeps
          1.2-1.7 cores busy verifying beside its matching
        type: integer
        minimum: 1
        default: 1
      mapping:
        description: >
          threads of one mapping run; 1 keeps seeded runs bit-identical (COLMAP's
          multi-threaded mappers depend on thread timing), and runs go in parallel anyway
        type: integer
        minimum: 1
        default: 1
      segmentation: {type: integer, minimum: 1, default: 2, description: onnxruntime threads of a segment job}
      validation: {type: integer, minimum: 1, default: 1, description: "threads of a validate job (Open3D ray casting)"}
$defs:
  scene:
    type: object
    additionalProperties: false
    oneOf:
      - required: [images]
      - required: [video]
      - required: [synthetic]
    properties:
      images: {x-feeds: [ingest], type: string, description: folder of images}
      video: {x-feeds: [ingest], type: string, description: video file; frames are extracted with OpenCV}
      fps: {x-feeds: [ingest], type: number, exclusiveMinimum: 0, description: frames per second taken from the video}
      max_frames: {x-feeds: [ingest], type: integer, minimum: 1, description: at most this many frames taken from the video}
      on_corrupt:
        x-feeds: [ingest]
        description: what to do with an image that cannot be decoded
        type: string
        enum: [fail, skip]
        default: fail
      single_camera:
        x-feeds: [ingest, extract_features, features]
        description: >
          all images share one camera (they must then share one size); false: a camera per
          image size (COLMAP starts one wherever the size or EXIF focal length changes)
        type: boolean
        default: true
      synthetic: {x-feeds: [synthesize], $ref: "#/$defs/synthetic"}
      camera_model:
        x-feeds: [extract_features, features]
        type: string
        enum: [SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV]
        default: SIMPLE_RADIAL
      camera_params:
        x-feeds: [extract_features, features]
        description: known intrinsics in the camera model's parameter order, comma separated
        type: string
        default: ""
      max_image_size: {x-feeds: [extract_features, features], type: integer, minimum: 64, default: 1600, description: "SIFT runs on images scaled down to at most this many pixels on the long side"}
      max_num_features: {x-feeds: [extract_features, features], type: integer, minimum: 64, default: 8192, description: SIFT features kept per image}
      matching:
        x-feeds: [capture_order, features]
        type: string
        enum: [exhaustive, sequential]
        default: exhaustive
      overlap: {x-feeds: [features], type: integer, minimum: 1, default: 10, description: sequential matching neighbours}
      order:
        x-feeds: [capture_order]
        description: >
          the capture order the fold verdict may rest on; auto decides from evidence (a video,
          sequential matching, EXIF capture times that never decrease in name order or that,
          sorted, make consecutive photos markedly the strongest neighbours (renamed or merged
          photos of one camera), or consecutive names that are markedly the strongest
          neighbours; else none; photos of more than one camera by their EXIF are a
          collection, since merged folders join one camera's pass to another's), a value
          forces it (exif: the time order; none: a photo collection taken in no order)
        type: string
        enum: [auto, video, sequential, exif, names, none]
        default: auto
      ground_truth:
        x-feeds: [registration, score_run, points_all, statistics]
        description: >
          a COLMAP model folder, or a folder of Strecha *.camera files, with the scene's image
          names; read when the config is loaded (not for synthetic scenes, which have their own)
        type: string
      segmentation: {$ref: "segmentation.schema.yaml"}
  synthetic:
    description: the built-in doppelganger square (semval.synthetic.SyntheticOptions)
    type: object
    additionalProperties: false
    default: {}
    properties:
      size: {type: number, exclusiveMinimum: 4, default: 20.0, description: "side of the square (a street: its length), metres"}
      floors: {type: integer, minimum: 1, maximum: 8, default: 3, description: floors of every facade}
      duplicate_facades:
        description: >
          true: opposite facades (and the ground, and mirrored parked cars) are 180-degree
          copies; pair: only one pair of opposite facades is copied, the other two distinct (as at
          Brunswick Square, one side open); false: every facade its own
        enum: [true, false, pair]
        default: true
      distinguishing_objects: {type: integer, minimum: 0, maximum: 16, default: 2, description: "objects on one side only (tree, shop sign, parked car, graffiti): what tells duplicated facades apart"}
      num_images: {type: integer, minimum: 2, default: 36, description: frames rendered along the walk}
      width: {type: integer, minimum: 32, default: 640, description: "image width, pixels"}
      height: {type: integer, minimum: 32, default: 480, description: "image height, pixels"}
      fov_degrees: {type: number, exclusiveMinimum: 10, exclusiveMaximum: 150, default: 65.0, description: horizontal field of view of the camera}
      ring_radius: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 0.4, default: 0.2, description: "radius of the camera ring, as a fraction of the square's size"}
      path_degrees:
        description: >
          how far round the ring the camera walks, spread evenly over num_images; over 360 it
          walks the ring several times in smaller steps, a video-like walk for `matching:
          sequential` (e.g. 3.6 x num_images: 100 frames per loop); each frame has its own
          height, heading and pitch jitter, so later loops are other views of the same places
        type: number
        exclusiveMinimum: 0
        default: 360.0
      parked_cars: {type: integer, minimum: 0, default: 1, description: "parked cars per pair of opposite sides (180-degree symmetric where the facades are copies)"}
      people: {type: integer, minimum: 0, default: 4, description: "people walking through the scene (a dynamic class: motion removal's case)"}
      people_turn_back:
        description: >
          true: the walking people turn back 0.5 m before the facades, so a long walk keeps
          meeting them; false: they walk straight on and leave the square within a few dozen
          frames (the demo's scene)
        type: boolean
        default: false
      unordered:
        description: >
          true: the images are named photo_NNNN.jpg in a seeded shuffle of the walk, an
          unordered photo collection (the fold verdict must not take the names as capture order)
        type: boolean
        default: false
      layout:
        description: >
          square: the ring of four facades; street: a straight row of houses along x, size
          metres long, walked sideways at street_distance from it, looking at it (as street
          photos are taken); duplicate_facades then repeats street_styles facade styles along
          the row, false gives every house its own
        enum: [square, street]
        default: square
      street_houses: {type: integer, minimum: 2, default: 8, description: "street: houses in the row"}
      street_styles: {type: integer, minimum: 1, default: 2, description: "street: facade styles repeated along the row"}
      street_distance: {type: number, exclusiveMinimum: 0, default: 9.0, description: "street: metres from the walk to the facades"}
      seed: {type: integer, minimum: 0, default: 0, description: "seed of textures, placements, walkers and camera jitter: one seed, one scene"}
      supersample: {type: integer, minimum: 1, maximum: 4, default: 2, description: "rays per pixel along each axis (anti-aliasing)"}
      texture_px_per_m: {type: integer, minimum: 16, default: 96, description: texture resolution of the facades and the ground}
