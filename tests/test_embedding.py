"""embed_views: the oracle's object-id path and the sliced mask reads give what the per-level path gave."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.core.errors import InputError
from pipeline.core.resume import ItemCheckpoints
from pipeline.core.schemas import FEATURES, MASKS
from pipeline.core.store import open_store, write_store
from pipeline.preprocess import maskpack
from pipeline.preprocess.embedding import view_levels
from pipeline.preprocess.encoders.base import LevelMasks
from pipeline.preprocess.encoders.oracle import OracleImage

REPO = Path(__file__).resolve().parents[1]


def _view_levels_reference(masks_store, v: int, hw: tuple[int, int]) -> list[LevelMasks]:
    """The former view_levels: every field read whole, per level (slow, obviously right)."""
    counts, offsets = masks_store["counts"], masks_store["offsets"]
    out = []
    for li in range(counts.shape[1]):
        a, n = int(offsets[v, li]), int(counts[v, li])
        rows = slice(a, a + n)
        m = maskpack.unpack(masks_store["bits"], masks_store["bit_offset"][rows], masks_store["crop"][rows], hw)
        obj = masks_store["object"][rows] if "object" in masks_store else None
        out.append(LevelMasks(m, masks_store["boxes"][rows], masks_store["scores"][rows], obj))
    return out


class _PerLevel:
    """An oracle without `embed_objects`, so embed_views takes the per-level path (the reference)."""

    def __init__(self, oracle: OracleImage):
        self.oracle, self.dim, self.calls = oracle, oracle.dim, 0

    def embed_masks(self, image, level, view_index):
        self.calls += 1
        return self.oracle.embed_masks(image, level, view_index)


def _random_masks_store(path: Path, with_object: bool, V: int = 3, L: int = 3, hw=(9, 11)):
    """A masks.zarr of random overlapping masks, some levels empty and some masks empty (SAM-like)."""
    rng = np.random.default_rng(0)
    counts = rng.integers(0, 5, (V, L)).astype(np.int32)  # [V, L]
    counts[1, 2] = 0
    masks = rng.random((int(counts.sum()), *hw)) > 0.6  # bool [M, H, W]
    masks[2] = False
    bits, bit_offset, crop = maskpack.pack(masks)
    offsets = np.concatenate([[0], np.cumsum(counts.ravel())[:-1]]).reshape(V, L).astype(np.int64)  # [V, L]
    view, level = np.divmod(np.repeat(np.arange(V * L), counts.ravel()), L)  # [M], [M]
    arrays = {"seg": np.zeros((V, L, *hw), np.int32), "offsets": offsets, "counts": counts,
              "boxes": rng.random((len(masks), 4)).astype(np.float32),
              "scores": rng.random(len(masks)).astype(np.float32),
              "view": view.astype(np.int32), "level": level.astype(np.int32),
              "mask": (np.arange(len(masks)) - offsets.ravel()[view * L + level]).astype(np.int32),
              "bits": bits, "bit_offset": bit_offset, "crop": crop}
    if with_object:
        arrays["object"] = rng.integers(1, 4, len(masks)).astype(np.int32)
    write_store(path, MASKS, arrays, stage="test", params={},
                attrs={"scene": "t", "levels": ["s", "m", "l"], "backend": "oracle" if with_object else "sam"})
    return open_store(path, MASKS)


@pytest.mark.parametrize("with_object", [False, True])
def test_view_levels_equals_whole_field_reads(tmp_path, with_object):
    store = _random_masks_store(tmp_path / "masks.zarr", with_object)
    for v in range(3):
        got, ref = view_levels(store, v, (9, 11)), _view_levels_reference(store, v, (9, 11))
        assert len(got) == len(ref) == 3
        for g, r in zip(got, ref):
            for k in ("masks", "boxes", "scores", "object_ids"):
                a, b = getattr(g, k), getattr(r, k)
                assert (a is None) == (b is None) and (a is None or (a.dtype == b.dtype and np.array_equal(a, b)))


def test_oracle_without_object_field_names_store_and_field(tmp_path):
    from pipeline.preprocess.embedding import embed_views

    store = _random_masks_store(tmp_path / "masks.zarr", with_object=False)
    oracle = OracleImage({1: "mug"})
    with pytest.raises(InputError, match=r"masks\.zarr: field 'object' is missing"):
        embed_views(np.zeros((3, 9, 11, 3), np.uint8), store, oracle, ItemCheckpoints(tmp_path / "ck", 0), 512)


def _hash_tree(path: Path) -> dict[str, str]:
    return {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_oracle_embed_stage_bytes_equal_the_per_level_path(tmp_path, monkeypatch):
    """The real stage on a small synthetic scene (demo profile: oracle backends, noise 0.3): features.zarr from
    the object-id path and from the per-level embed_masks path are byte-identical."""
    from pipeline.core.context import make_context
    from pipeline.synth import SynthConfig, write_lerf_scene
    from stages import embed, import_scene, segment

    root = tmp_path / "root"
    write_lerf_scene(root / "data" / "scenes" / "tiny", SynthConfig(n_views=5, width=48, height=36, n_points=300,
                                                                    eval_frames=(2,), seed=3))
    doc = yaml.safe_load((REPO / "params.yaml").read_text())
    doc["scenes"] = {"tiny": "demo"}
    params = root / "params.yaml"
    params.write_text(yaml.safe_dump(doc, sort_keys=False))

    def run(mod):
        ctx = make_context(mod.NAME, tuple(mod.NAMESPACES), "tiny", None, params, root)
        mod.run(ctx)
        return ctx.paths.store("features")

    for mod in (import_scene, segment):
        run(mod)
    fast = _hash_tree(run(embed))
    made = []

    def per_level(*a, **k):
        made.append(_PerLevel(embed_mask_embedder(*a, **k)))
        return made[-1]

    embed_mask_embedder = embed.make_mask_embedder
    monkeypatch.setattr(embed, "make_mask_embedder", per_level)
    path = run(embed)
    assert made and made[0].calls == 5 * 4  # views x levels: the reference path really ran
    assert _hash_tree(path) == fast
    assert open_store(path, FEATURES).sizes["M"] > 0


class _Batched(_PerLevel):
    """A BatchMaskEmbedder: embed_views must hand it all levels of a view at once."""

    def __init__(self, oracle: OracleImage):
        super().__init__(oracle)
        self.batches = []

    def embed_many(self, items):
        items = list(items)
        self.batches.append(len(items))
        for image, level in items:
            yield self.oracle.embed_masks(image, level, 0)


def test_embed_views_takes_the_declared_hooks(tmp_path):
    """ObjectEmbedder (embed_objects) and BatchMaskEmbedder (embed_many) are declared protocols: the oracle and CLIP
    classes are what they say, and embed_views takes each one's path (same features as the per-level one)."""
    from pipeline.preprocess.embedding import embed_views
    from pipeline.preprocess.encoders.base import BatchMaskEmbedder, ObjectEmbedder
    from pipeline.preprocess.encoders.clip import OpenClipEncoder

    assert issubclass(OracleImage, ObjectEmbedder) and not issubclass(OracleImage, BatchMaskEmbedder)
    assert issubclass(OpenClipEncoder, BatchMaskEmbedder) and not issubclass(OpenClipEncoder, ObjectEmbedder)
    store = _random_masks_store(tmp_path / "masks.zarr", with_object=True)
    images = np.zeros((3, 9, 11, 3), np.uint8)
    oracle = OracleImage({1: "mug", 2: "red apple", 3: "plate"})
    per_level, batched = _PerLevel(oracle), _Batched(oracle)
    ref, _ = embed_views(images, store, per_level, ItemCheckpoints(tmp_path / "a", 0), 512)
    got, _ = embed_views(images, store, batched, ItemCheckpoints(tmp_path / "b", 0), 512)
    objs, _ = embed_views(images, store, oracle, ItemCheckpoints(tmp_path / "c", 0), 512)
    assert per_level.calls == 9 and batched.batches == [3, 3, 3] and batched.calls == 0
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(objs, ref)  # view index 0 everywhere: no noise, so the paths agree
