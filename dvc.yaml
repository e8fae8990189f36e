# The OpenGaFF graph. Scenes come from params.yaml `scenes:` (scene -> profile); each stage declares exactly the
# params keys it reads (base, its namespace, profiles.<profile>.<namespace>) and the library modules it uses.
stages:
  synth:
    foreach: ${synth}
    do:
      cmd: opengaff synth ${key}
      deps:
        - pipeline/synth
        - stages/synth.py
      params:
        - synth.${key}
      outs:
        - data/scenes/${key}

  import:
    foreach: ${scenes}
    do:
      cmd: opengaff import ${key} --profile ${item}
      deps:
        - data/scenes/${key}
        - stages/import_scene.py
        - pipeline/scene.py
        - pipeline/scannet.py
        - pipeline/store.py
        - pipeline/schemas.py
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
        - pipeline/segmentation.py
        - pipeline/encoders
        - pipeline/maskpack.py
        - pipeline/resume.py
        - pipeline/store.py
        - pipeline/schemas.py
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
        - pipeline/embedding.py
        - pipeline/encoders
        - pipeline/maskpack.py
        - pipeline/resume.py
        - pipeline/store.py
        - pipeline/schemas.py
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
        - pipeline/pca.py
        - pipeline/store.py
        - pipeline/schemas.py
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
        - pipeline/codebook.py
        - pipeline/store.py
        - pipeline/schemas.py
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
