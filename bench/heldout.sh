#!/usr/bin/env bash
# A generated scene that tuning never saw, through the whole chain in a fresh root (not the repo's data/):
#
#   bench/heldout.sh NAME 'SYNTH_DICT' [ROOT_PARENT]
#   e.g. bench/heldout.sh held_large "{'kind': 'lerf', 'objects': 'table_large', 'layout': 9, 'n_views': 40,
#                                     'label_stride': 5, 'seed': 9}"
#
# Writes ROOT_PARENT/NAME (default /tmp/opengaff-heldout/NAME) with a params.yaml = the repo's, whose synth: and
# scenes: hold only NAME (profile demo), runs every stage with `opengaff` (the same commands dvc.yaml runs) and
# prints the scene's metrics (of ceiling, 3D/2D mIoU, ceilings, no-match probe). Run from the repo's venv.
set -euo pipefail
name=$1; synth=$2; R=${3:-/tmp/opengaff-heldout}/$name
REPO=$(cd "$(dirname "$0")/.." && pwd)
rm -rf "$R"; mkdir -p "$R"
export OPENGAFF_PLAIN_PROGRESS=1
python - "$REPO/params.yaml" "$R/params.yaml" "$name" "$synth" <<'PY'
import ast, sys, yaml
src, dst, name, synth = sys.argv[1:]
p = yaml.safe_load(open(src))
p["synth"], p["scenes"] = {name: ast.literal_eval(synth)}, {name: "demo"}
yaml.safe_dump(p, open(dst, "w"))
PY
opengaff synth "$name" --params "$R/params.yaml" --root "$R" > "$R/synth.log" 2>&1
for st in import segment embed pca codebook stage1 stage2 query metrics; do
  opengaff "$st" "$name" --profile demo --params "$R/params.yaml" --root "$R" > "$R/$st.log" 2>&1 ||
    { echo "heldout: $st failed, see $R/$st.log"; exit 1; }
done
python - "$R/data/metrics/$name.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
print(sys.argv[1])
print("of ceiling", {k: round(v, 3) for k, v in d["of_ceiling"].items()})
print("3D mIoU", d["lerf3d"]["miou"], "Acc@0.25", d["lerf3d"]["acc_25"], "| 2D mIoU", d["lerf2d"]["miou"],
      "| ceilings 2D", d["ceiling"]["lerf2d"]["miou"], "3D", d["ceiling"]["lerf3d"]["miou"],
      "| pairs", d["lerf3d"]["n_pairs"], "| no match", d.get("no_match"))
PY
