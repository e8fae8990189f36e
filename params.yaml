# OpenGaFF parameters. One namespace per stage (the paper's settings), `base` for all stages, `scenes:` (scene ->
# settings profile) and `profiles:` (per-profile overrides of any namespace; every profile lists every namespace,
# `{}` for none, because DVC tracks `profiles.<profile>.<namespace>` for each stage).
# Adding a scene: put it under data/scenes/NAME, add `NAME: paper` under scenes:, run `dvc repro`.

scenes:
  demo: demo

# Synthetic scenes the `synth` stage generates under data/scenes/<name> (see pipeline/synth.py SynthConfig).
synth:
  demo:
    kind: lerf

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

segment:
  backend: sam
  levels: [default, s, m, l]
  sam:
    model_type: vit_h
    checkpoint: checkpoints/sam_vit_h_4b8939.pth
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
  n_init: 4
  max_iter: 100
  silhouette_sample: 10000

profiles:
  paper:
    base: {}
    import: {}
    segment: {}
    embed: {}
    pca: {}
    codebook: {}
  demo:
    base: {}
    import:
      holdout_every: 8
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
