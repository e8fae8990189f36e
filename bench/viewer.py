"""`opengaff view`'s time-to-frame: what the server does per camera pose (viser camera -> w2c/K, the frame of a
display mode through pipeline/query/viewer.py's ViewerCore, the JPEG viser sends), and the query update a new text costs.

- `--scene NAME` (default demo): the trained scene as `view` loads it, a 1000x600 canvas (the CPU renders at most
  320 px on the long side, as the page says; CUDA the canvas size), poses orbiting the first eval view.
- `--gaussians N --size WxH` (the H100 figure: 1,000,000 at 988x731): a synthetic scene of that size, random
  feature field and codebook attention (d 16, 64 codes, 3 levels), the oracle text encoder, rendered at WxH.
The browser's own decode and draw are not included.

    python -m bench.viewer [--scene demo] [--device cpu|cuda]
    python -m bench.viewer --gaussians 1000000 --size 988x731 --device cuda
    python -m bench.viewer --smoke
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch

from bench.common import ROOT, Report, lerf_cameras_np, parser, random_gaussians, setup, time_fn
from pipeline.query.viewer import MODES, ViewerCore, ViserCamera, render_size, view_to_camera

CANVAS = (1000, 600)


def _orbit(cam: ViserCamera, n: int) -> list[ViserCamera]:
    """n poses turning the camera about its own vertical axis by up to +-10 degrees (a user dragging)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = cam.wxyz
    R = Rotation.from_quat([x, y, z, w])
    out = []
    for a in np.linspace(-10, 10, n):
        q = (R * Rotation.from_euler("y", a, degrees=True)).as_quat()
        out.append(dataclasses.replace(cam, wxyz=np.array([q[3], q[0], q[1], q[2]])))
    return out


def trained_scene(name: str, dev: torch.device):
    from pipeline.core.context import make_context
    from pipeline.preprocess.embedding import EmbedConfig
    from pipeline.query.answer import QueryConfig
    from pipeline.query.viewer import load_scene
    from stages import view as mod

    ctx = make_context(mod.NAME, mod.NAMESPACES, name, None, ROOT / "params.yaml", ROOT)
    sc = load_scene(ctx.paths, ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig), ctx.base.seed, dev)
    cam = view_to_camera(sc.start, sc.start_K, *sc.size)
    return sc.core, dataclasses.replace(cam, width=CANVAS[0], height=CANVAS[1]), "white plate"


def synthetic_scene(n: int, W: int, H: int, seed: int, dev: torch.device):
    from pipeline.models.attention import CodebookAttention
    from pipeline.models.field import GaussianFeatureField
    from pipeline.models.trained import Stage1Model
    from pipeline.preprocess.encoders.oracle import OracleText
    from pipeline.query.answer import QueryConfig, SceneQuerier
    from pipeline.query.scores import Selection3DConfig

    torch.manual_seed(seed)
    K, w2c = lerf_cameras_np(8, W, H, seed)
    g = random_gaussians(n, K, w2c, W, H, 3, seed, dev)
    g["sem_opacities"] = torch.nn.Parameter(g["opacities"].detach().clone())
    for t in g.values():
        t.requires_grad_(False)
    field = GaussianFeatureField(n_levels=3, dim=16).to(dev).eval()
    field.set_bounds(g["means"])
    model = Stage1Model(g, field, ("s", "m", "l"), 1.0, torch.ones(n, device=dev))
    mods = [CodebookAttention(16, 512, 64, 128, seed=seed + i).to(dev).eval() for i in range(3)]
    # random decoders rarely beat the negatives: no_match 0 makes the query select, so the highlight mode has a
    # selection to draw (the frame cost, not the answer, is measured here)
    cfg = QueryConfig(selection=Selection3DConfig(no_match=0.0))
    sq = SceneQuerier(model, mods, OracleText(dim=512, seed=seed), cfg, dev)
    core = ViewerCore(sq, ["s", "m", "l"], dev, max_side=max(W, H))
    return core, view_to_camera(w2c[0], K[0], W, H), "red apple"


def jpeg_encoder(config: dict):
    """viser's own encoder (what set_background_image sends); PIL's JPEG where viser is not installed (a device
    machine's bare image), recorded in the config."""
    try:
        from viser._scene_api import _encode_image_binary

        config["jpeg"] = "viser"
        return _encode_image_binary
    except ImportError:
        import io

        from PIL import Image

        def encode(img, fmt, jpeg_quality=90):
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="JPEG", quality=jpeg_quality)
            return fmt, buf.getvalue()

        config["jpeg"] = "PIL (viser not installed)"
        return encode


def main(argv: list[str] | None = None) -> dict:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="demo", help="trained scene (ignored with --gaussians)")
    p.add_argument("--gaussians", type=int, default=None, help="a synthetic scene of N Gaussians instead")
    p.add_argument("--size", default="988x731", help="WxH of the synthetic scene's frames")
    p.add_argument("--iters", type=int, default=None, help="poses per timed repeat (default 10; smoke 2)")
    args = p.parse_args(argv)
    dev = setup(args)
    smoke = args.smoke
    if smoke and args.gaussians is None:
        args.gaussians, args.size = 2000, "48x36"
    if args.gaussians:
        W, H = (int(v) for v in args.size.split("x"))
        core, cam, text = synthetic_scene(args.gaussians, W, H, args.seed, dev)
        what = f"synthetic, {args.gaussians:,} Gaussians"
    else:
        core, cam, text = trained_scene(args.scene, dev)
        what = f"scene {args.scene}, {len(core.sq.g['means']):,} Gaussians"
    fw, fh = render_size(cam.width, cam.height, core.max_side)
    iters = args.iters or (2 if smoke else 10)
    warm, reps = (1, 2) if smoke else (3, 3)
    rep = Report("viewer", dev, list(argv if argv is not None else sys.argv[1:]),
                 {"smoke": smoke, "scene": what, "canvas": [cam.width, cam.height], "frame": [fw, fh],
                  "max_side": core.max_side, "query": text, "poses_per_repeat": iters})
    poses = _orbit(cam, iters)
    _encode_image_binary = jpeg_encoder(rep.config)

    q = core.query
    t = time_fn(lambda: (q.update(text=""), q.update(text=text)), dev, warmup=1, iters=1, repeats=reps)
    rep.add("query_ms", f"new text: encode + 3D selection over {what}", t.median, "ms", extra=t.as_dict())
    rep.add("n_selected", f"Gaussians '{text}' selects", q.answer.n_selected, "", note=q.answer.status(0.5))
    for mode in MODES:
        i = [0]

        def frame() -> None:
            img = core.camera_frame(mode, poses[i[0] % len(poses)])
            _encode_image_binary(img, "jpeg", jpeg_quality=90)
            i[0] += 1

        t = time_fn(frame, dev, warmup=warm, iters=iters, repeats=reps)
        key = mode.split()[0].lower()
        target = ("< 1000 ms (CPU, demo)" if dev.type == "cpu" else ">= 30 fps (H100, 1M, 988x731)") \
            if mode == "Relevancy heatmap" else ""
        rep.add(f"{key}_ms", f"time to frame, {mode}, {fw}x{fh} ({what})", t.median, "ms", target=target,
                extra=t.as_dict())
        rep.add(f"{key}_fps", f"frames per second, {mode}", 1e3 / t.median, "fps")
    # typing at a still camera: the pose's RGB frame and LD maps are kept, only the text's part is redone
    texts = [text, "x " + text]
    j = [0]

    def retype() -> None:
        q.update(text=texts[j[0] % 2])
        img = core.camera_frame("Relevancy heatmap", cam)
        _encode_image_binary(img, "jpeg", jpeg_quality=90)
        j[0] += 1

    t = time_fn(retype, dev, warmup=warm, iters=iters, repeats=reps)
    rep.add("retype_ms", f"new text at a still camera: query update + heatmap frame, {fw}x{fh}", t.median, "ms",
            extra=t.as_dict())
    return rep.finish(args.out)


if __name__ == "__main__":
    main()
