# OpenGaFF parameters. One namespace per stage (the paper's settings), `base` for all stages, `scenes:` (scene ->
# settings profile) and `profiles:` (per-profile overrides of any namespace; every profile lists every namespace,
# `{}` for none, because DVC tracks `profiles.<profile>.<namespace>` for each stage).
# Adding a scene: put it under data/scenes/NAME, add `NAME: own` (or `NAME: own_oracle`) under scenes:, run
# `opengaff check NAME`, then `dvc repro`.

scenes:
  demo: demo
  eval_mixed: demo
  eval_large: demo
  demo_scannet: scannet_demo

# Synthetic scenes the `synth` stage generates under data/scenes/<name> (see pipeline/synth.py SynthConfig).
# The LERF-kind scenes hold every 5th view out of training and label exactly those (label_stride = the demo
# profile's import.holdout_every), so 2D/3D metrics are measured on views training never saw; three layouts and
# object sets (eval_*) keep quality figures from being tuned to one scene.
synth:
  demo:
    kind: lerf
    n_views: 40
    label_stride: 5
  eval_mixed:  # 9 objects sharing colours and nouns (two apples, two mugs, a blue mug and a blue bowl), layout 1
    kind: lerf
    objects: table_mixed
    layout: 1
    n_views: 40
    label_stride: 5
    seed: 1
  eval_large:  # 12 objects, random layout 2
    kind: lerf
    objects: table_large
    layout: 2
    n_views: 40
    label_stride: 5
    seed: 2
  demo_scannet:  # a ScanNet-layout room (color/, pose/, intrinsic/, *_vh_clean_2(.labels).ply), NYU40 labels
    kind: scannet
    objects: room
    n_views: 200
    width: 96
    height: 72
    fov_x_deg: 70.0
    n_points: 20000
    eval_frames: []

base:
  seed: 0
  device: auto

import:
  downscale: 1
  max_side: 0
  holdout_every: 0
  kind: auto
  frame_skip: 20
  min_views: 2
  undistort: auto  # distorted COLMAP cameras -> pycolmap-undistorted copy in data/artifacts/<scene>/undistorted (no labels)

segment:
  backend: sam
  levels: [default, s, m, l]
  sam:
    model_type: vit_h
    checkpoint: data/weights/sam_vit_h_4b8939.pth
    points_per_side: 32
    points_per_batch: 64
    pred_iou_thresh: 0.7
    stability_score_thresh: 0.85
    box_nms_thresh: 0.7
    crop_n_layers: 1
    crop_n_points_downscale_factor: 1
    min_mask_region_area: 100
    nms_iou: 0.8
    nms_score: 0.7
    nms_inner: 0.5

embed:
  backend: open_clip
  model: ViT-B-16
  pretrained: laion2b_s34b_b88k
  batch_size: 256
  oracle_dim: 512
  oracle_noise: 0.0

pca:
  dim: 16

codebook:
  k_min: 8
  k_max: 64
  n_init: 16  # k-means restarts per k: with 4, k = 14 on eval_large found a local optimum (silhouette 0.61 < 0.68)
  max_iter: 100
  silhouette_sample: 10000

stage1:  # paper: 30k iterations, appearance only for the first 15k, then jointly the feature field (lambda_LD 0.01)
  # groups: pipeline/train/stage1_config.py (densify uses gsplat DefaultStrategy's own names)
  schedule:
    iterations: 30000
    feature_start: 15000
    batch_size: 1
    log_every: 100
    eval_every: 0
    ckpt_every: 1000
  appearance:
    sh_degree: 3
    sh_degree_interval: 1000
    ssim_lambda: 0.2
    frozen_points: false
  densify:
    refine_start_iter: 500
    refine_stop_iter: 15000
    refine_every: 100
    reset_every: 3000
  field:
    levels: [s, m, l]
    ld_dim: 16
    pe_freqs: 10
    width: 128
    layers: 3
    contract: true
    lr: 1.0e-3
    lambda_ld: 0.01
    lambda_sem_alpha: 0.01
    sem_opacity_start: appearance

stage2:  # paper: 10k iterations, 32,768 sampled pixels, d_h 128, lambda_entropy 0.001
  iterations: 10000
  n_pixels: 32768
  d_h: 128
  lr: 1.0e-3
  lr_codebook: 1.0e-3
  lambda_entropy: 0.001
  codebook_init: kmeans
  decoder: attention
  pool_per_view: 65536
  log_every: 100
  ckpt_every: 1000

query:
  selection:  # pipeline/query/scores.py Selection3DConfig; gap and no_match measured in BENCHMARKS.md ("Right answers")
    rule: gap
    gap: 0.15
    smooth_k: 10
    tau: 0.6
    no_match: 0.5
    min_support: 0.01
    min_opacity: null
    level: null
  alpha_thresh: 0.7
  temperature: 10.0
  negatives: [object, things, stuff, texture]
  point_level: l
  point_min_opacity: 0.1
  # the no-match probe: each phrase sharing no word with the scene's objects must select nothing (metrics no_match)
  absent_phrases: [piano, umbrella, giraffe, laptop, bicycle, teapot, spaceship, violin, elephant, toaster,
    keyboard, skateboard, lighthouse, volcano, penguin, helicopter, cactus, saxophone, tractor, jellyfish, snowman,
    castle, kangaroo, microscope, waterfall, dinosaur, motorcycle, telescope, pineapple, submarine, hot air balloon,
    electric guitar, traffic light, fire hydrant, golden retriever, office printer, silver trumpet, paper lantern,
    purple octopus, striped zebra]

metrics:
  protocol: langsplat
  mask_thresh: 0.4
  pictures: true

profiles:
  # Your own scene (README "Adding a scene"): `own` = the paper's settings with your SAM and OpenCLIP checkpoints
  # (segment.sam.checkpoint, embed.pretrained); `own_oracle` = your own masks and object names instead of SAM and
  # CLIP (oracle/masks/<stem>.png id maps, oracle/objects.json), no checkpoints. `opengaff check` says what is missing.
  own:
    base: {}
    import: {}
    segment:
      backend: sam
      sam:
        checkpoint: data/weights/sam_vit_h_4b8939.pth
    embed:
      backend: open_clip
      pretrained: laion2b_s34b_b88k
    pca: {}
    codebook: {}
    stage1: {}
    stage2: {}
    query: {}
    metrics: {}
  own_oracle:
    base: {}
    import: {}
    segment:
      backend: oracle
    embed:
      backend: oracle
    pca: {}
    codebook: {}
    stage1: {}
    stage2: {}
    query: {}
    metrics: {}
  paper:
    base: {}
    import: {}
    segment: {}
    embed: {}
    pca: {}
    codebook: {}
    stage1: {}
    stage2: {}
    query: {}
    metrics: {}
  demo:
    base: {}
    import:
      holdout_every: 5
    segment:
      backend: oracle
      levels: [default, s, m, l]
    embed:
      backend: oracle
      oracle_noise: 0.3
    pca: {}
    codebook:
      k_min: 4
      k_max: 16
    stage1:
      schedule:
        iterations: 600
        feature_start: 300
        log_every: 20
        ckpt_every: 100
      appearance:
        sh_degree: 1
        sh_degree_interval: 100
      densify:
        refine_start_iter: 100
        refine_stop_iter: 300
        refine_every: 50
        reset_every: 100000
      field:
        lr: 0.003  # the short schedule's 300 joint iterations (paper: 15k at 1e-3)
    stage2:
      iterations: 300
      n_pixels: 4096
      pool_per_view: 8192
      log_every: 20
      ckpt_every: 100
    query: {}
    metrics: {}
  scannet_demo:  # the ScanNet point protocol on CPU: frozen points (Gaussian i = vertex i), oracle backends
    base: {}
    import:
      frame_skip: 20
    segment:
      backend: oracle
      levels: [default, s, m, l]
    embed:
      backend: oracle
      oracle_noise: 0.3
    pca: {}
    codebook:
      k_min: 4
      k_max: 16
    stage1:
      schedule:
        iterations: 300
        feature_start: 100
        log_every: 20
        ckpt_every: 100
      appearance:
        sh_degree: 1
        sh_degree_interval: 100
        frozen_points: true
      densify:
        refine_stop_iter: 0
        reset_every: 100000
      field:
        levels: [default]
    stage2:
      iterations: 300
      n_pixels: 4096
      pool_per_view: 8192
      log_every: 20
      ckpt_every: 100
    query:
      point_level: default
    metrics: {}
