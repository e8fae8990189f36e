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

profiles:
  paper:
    base: {}
    import: {}
  demo:
    base: {}
    import:
      holdout_every: 8
