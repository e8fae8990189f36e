# The OpenGaFF graph. Scenes come from params.yaml `scenes:` (scene -> profile); each stage declares exactly the
# params keys it reads (base, its namespace, profiles.<profile>.<namespace>) and the library modules it uses.
stages:
  synth:
    foreach: ${synth}
    do:
      cmd: opengaff synth ${key}
      deps:
        - stages/synth.py
        - pipeline/scene/axes.py
        - pipeline/scene/ply.py
        - pipeline/synth
      params:
        - synth.${key}
      outs:
        - data/scenes/${key}

  check:  # pre-flight before any stage runs: layout, camera models, label files, checkpoints (one line each)
    foreach: ${scenes}
    do:
      cmd: opengaff check ${key} --profile ${item}
      deps:
        - data/scenes/${key}
        - stages/check.py
        - pipeline/core/resume.py
        - pipeline/preprocess/embedding.py
        - pipeline/preprocess/encoders
        - pipeline/preprocess/maskpack.py
        - pipeline/preprocess/segmentation.py
        - pipeline/scene/labels.py
        - pipeline/scene/lerf.py
        - pipeline/scene/preflight.py
        - pipeline/scene/undistort.py
      params:
        - base
        - import
        - segment
        - embed
        - profiles.${item}.base
        - profiles.${item}.import
        - profiles.${item}.segment
        - profiles.${item}.embed
      outs:
        - data/artifacts/${key}/check.json  # cached, so a run-cache restore (opengaff batch) skips the check too

  import:
    foreach: ${scenes}
    do:
      cmd: opengaff import ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/check.json
        - data/scenes/${key}
        - stages/import_scene.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/scene/axes.py
        - pipeline/scene/lerf.py
        - pipeline/scene/ply.py
        - pipeline/scene/scannet.py
        - pipeline/scene/undistort.py
      params:
        - base
        - import
        - profiles.${item}.base
        - profiles.${item}.import
      outs:
        - data/artifacts/${key}/views.zarr

  segment:
    foreach: ${scenes}
    do:
      cmd: opengaff segment ${key} --profile ${item}
      deps:
        - data/scenes/${key}
        - data/artifacts/${key}/views.zarr
        - stages/segment.py
        - pipeline/core/resume.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/preprocess/encoders/base.py
        - pipeline/preprocess/encoders/nms.py
        - pipeline/preprocess/encoders/oracle.py
        - pipeline/preprocess/encoders/sam.py
        - pipeline/preprocess/maskpack.py
        - pipeline/preprocess/segmentation.py
      params:
        - base
        - segment
        - profiles.${item}.base
        - profiles.${item}.segment
      outs:
        - data/artifacts/${key}/masks.zarr

  embed:
    foreach: ${scenes}
    do:
      cmd: opengaff embed ${key} --profile ${item}
      deps:
        - data/scenes/${key}
        - data/artifacts/${key}/views.zarr
        - data/artifacts/${key}/masks.zarr
        - stages/embed.py
        - pipeline/core/resume.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/preprocess/embedding.py
        - pipeline/preprocess/encoders/base.py
        - pipeline/preprocess/encoders/clip.py
        - pipeline/preprocess/encoders/crops.py
        - pipeline/preprocess/encoders/oracle.py
        - pipeline/preprocess/maskpack.py
      params:
        - base
        - embed
        - profiles.${item}.base
        - profiles.${item}.embed
      outs:
        - data/artifacts/${key}/features.zarr

  pca:
    foreach: ${scenes}
    do:
      cmd: opengaff pca ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/features.zarr
        - stages/pca.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/preprocess/pca.py
      params:
        - base
        - pca
        - profiles.${item}.base
        - profiles.${item}.pca
      outs:
        - data/artifacts/${key}/pca.zarr

  codebook:
    foreach: ${scenes}
    do:
      cmd: opengaff codebook ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/features.zarr
        - stages/codebook.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/preprocess/codebook.py
        - pipeline/preprocess/pca.py
      params:
        - base
        - codebook
        - profiles.${item}.base
        - profiles.${item}.codebook
      outs:
        - data/artifacts/${key}/codebook.zarr
      plots:
        - data/artifacts/${key}/plots/codebook_silhouette.csv:
            x: k
            y: silhouette
            cache: false

  stage1:
    foreach: ${scenes}
    do:
      cmd: opengaff stage1 ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/views.zarr
        - data/artifacts/${key}/masks.zarr
        - data/artifacts/${key}/pca.zarr
        - stages/stage1.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/models/field.py
        - pipeline/models/gaussians.py
        - pipeline/render/__init__.py
        - pipeline/render/fused.py
        - pipeline/render/gsplat_backend.py
        - pipeline/render/inputs.py
        - pipeline/render/projection.py
        - pipeline/render/scene.py
        - pipeline/render/sh.py
        - pipeline/render/tiles.py
        - pipeline/render/torch_backend.py
        - pipeline/render/weights.py
        - pipeline/scene/ply.py
        - pipeline/train/checkpoint.py
        - pipeline/train/losses.py
        - pipeline/train/stage1.py
        - pipeline/train/stage1_config.py
        - pipeline/train/stage1_eval.py
        - pipeline/train/stage1_strategy.py
        - pipeline/train/stage1_trainer.py
        - pipeline/train/supervision.py
      params:
        - base
        - stage1
        - profiles.${item}.base
        - profiles.${item}.stage1
      outs:
        - data/artifacts/${key}/stage1.zarr
        - data/artifacts/${key}/stage1.ply
      metrics:
        - data/metrics/${key}.stage1.json:
            cache: false
      plots:
        - data/artifacts/${key}/plots/stage1_curves.csv:
            x: step
            y: psnr
            cache: false

  stage2:
    foreach: ${scenes}
    do:
      cmd: opengaff stage2 ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/views.zarr
        - data/artifacts/${key}/masks.zarr
        - data/artifacts/${key}/features.zarr
        - data/artifacts/${key}/codebook.zarr
        - data/artifacts/${key}/stage1.zarr
        - stages/stage2.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/models
        - pipeline/render/__init__.py
        - pipeline/render/fused.py
        - pipeline/render/gsplat_backend.py
        - pipeline/render/inputs.py
        - pipeline/render/projection.py
        - pipeline/render/scene.py
        - pipeline/render/sh.py
        - pipeline/render/tiles.py
        - pipeline/render/torch_backend.py
        - pipeline/train/checkpoint.py
        - pipeline/train/stage2.py
        - pipeline/train/supervision.py
      params:
        - base
        - stage2
        - profiles.${item}.base
        - profiles.${item}.stage2
      outs:
        - data/artifacts/${key}/stage2.zarr
      plots:
        - data/artifacts/${key}/plots/stage2_curves.csv:
            x: step
            y: cos
            cache: false
        - data/artifacts/${key}/plots/stage2_codebook_usage.csv:
            x: entry
            y: count
            template: bar_horizontal
            cache: false

  query:
    foreach: ${scenes}
    do:
      cmd: opengaff query ${key} --profile ${item}
      deps:
        - data/scenes/${key}
        - data/artifacts/${key}/views.zarr
        - data/artifacts/${key}/stage1.zarr
        - data/artifacts/${key}/stage2.zarr
        - stages/query.py
        - pipeline/core/resume.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/metrics/classes.py
        - pipeline/models
        - pipeline/preprocess/embedding.py
        - pipeline/preprocess/encoders/base.py
        - pipeline/preprocess/encoders/clip.py
        - pipeline/preprocess/encoders/crops.py
        - pipeline/preprocess/encoders/oracle.py
        - pipeline/preprocess/maskpack.py
        - pipeline/query/answer.py
        - pipeline/query/ceiling.py
        - pipeline/query/relevancy.py
        - pipeline/query/scores.py
        - pipeline/render/__init__.py
        - pipeline/render/fused.py
        - pipeline/render/gsplat_backend.py
        - pipeline/render/inputs.py
        - pipeline/render/projection.py
        - pipeline/render/scene.py
        - pipeline/render/sh.py
        - pipeline/render/tiles.py
        - pipeline/render/torch_backend.py
        - pipeline/render/weights.py
        - pipeline/scene/labels.py
        - pipeline/scene/lerf.py
        - pipeline/scene/undistort.py
      params:
        - base
        - query
        - embed
        - profiles.${item}.base
        - profiles.${item}.query
        - profiles.${item}.embed
      outs:
        - data/artifacts/${key}/query.zarr

  metrics:
    foreach: ${scenes}
    do:
      cmd: opengaff metrics ${key} --profile ${item}
      deps:
        - data/artifacts/${key}/query.zarr
        - stages/metrics.py
        - pipeline/core/schemas.py
        - pipeline/core/store.py
        - pipeline/core/viz.py
        - pipeline/metrics/classes.py
        - pipeline/metrics/lerf2d.py
        - pipeline/metrics/lerf3d.py
        - pipeline/metrics/points.py
        - pipeline/metrics/report.py
        - pipeline/scene/labels.py
        - pipeline/scene/ply.py
      params:
        - base
        - metrics
        - profiles.${item}.base
        - profiles.${item}.metrics
      outs:
        - data/artifacts/${key}/pictures
      metrics:
        - data/metrics/${key}.json:
            cache: false
      plots:
        - data/artifacts/${key}/plots/queries.csv:
            x: pair
            y: iou_3d
            cache: false
