"""Scene presets: a textured table with everyday objects (LERF kind) and a furnished room (ScanNet kind).

Object names deliberately share words ("red apple" / "red mug" / "red toy chair", "green apple" / "green toy
chair"; in 'table_mixed' also nouns: "blue mug" / "yellow mug") so that open-vocabulary queries have near-miss
distractors. Table top at z = 0, world z up, metres. SynthConfig.layout >= 1 places a preset's objects anew
(seeded rejection sampling, random yaw, no overlapping footprints); layout 0 is the hand-placed arrangement.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from pipeline.core.errors import ParamError
from pipeline.synth.geometry import Material, Primitive, SceneGeometry, rot_zyx

WOOD = Material((0.62, 0.43, 0.26), "wood", scale=0.045, amp=0.12)
FLOOR = Material((0.55, 0.56, 0.58), "checker", scale=0.3, amp=0.22)
BROWN = Material((0.36, 0.22, 0.1), "solid")

# NYU40 ids of the room classes (OpenGaussian / ScanNet label convention; 0 = unannotated)
NYU40 = {"wall": 1, "floor": 2, "bed": 4, "chair": 5, "table": 7, "door": 8, "box": 0}


def _box(c, half, mat, oid=0, yaw=0.0, seed=0, faces=("+x", "-x", "+y", "-y", "+z", "-z")) -> Primitive:
    return Primitive("box", tuple(c), tuple(half), mat, oid, rot_zyx(yaw), seed, tuple(faces))


def _sph(c, r, mat, oid, seed=0) -> Primitive:
    return Primitive("ellipsoid", tuple(c), (r, r, r), mat, oid, tex_seed=seed)


def _ell(c, axes, mat, oid, yaw=0.0, pitch=0.0, seed=0) -> Primitive:
    return Primitive("ellipsoid", tuple(c), tuple(axes), mat, oid, rot_zyx(yaw, pitch), seed)


def _cyl(c, r, half_h, mat, oid, seed=0) -> Primitive:
    return Primitive("cylinder", tuple(c), (r, r, half_h), mat, oid, tex_seed=seed)


def _rot2(x: float, y: float, yaw_deg: float) -> tuple[float, float]:
    a = math.radians(yaw_deg)
    return x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a)


def _apple(x, y, yaw, oid, *, r, rgb, seed):
    # a sphere and a vertical stem on its axis: symmetric about the vertical axis, so yaw changes nothing
    return [_sph((x, y, r * 0.96), r, Material(rgb, "noise", 0.03, 0.12), oid, seed),
            _cyl((x, y, r * 1.9 + 0.006), 0.004, 0.008, BROWN, oid)]


def _mug(x, y, yaw, oid, *, rgb, seed):
    """A cylinder (coffee-coloured top cap) with a box handle pointing along yaw."""
    r, hh = 0.042, 0.05
    hx, hy = _rot2(r + 0.016, 0.0, yaw)
    mat = Material(rgb, "noise", 0.04, 0.07, cap_rgb=(0.24, 0.13, 0.06))
    return [_cyl((x, y, hh), r, hh, mat, oid, seed),
            _box((x + hx, y + hy, hh), (0.018, 0.006, 0.03), Material(rgb, "solid"), oid, yaw)]


def _toy_chair(x, y, yaw, oid, *, rgb, seed):
    mat = Material(rgb, "noise", 0.03, 0.08)
    seat_z, leg_h = 0.07, 0.032
    out = [_box((x, y, seat_z), (0.04, 0.04, 0.006), mat, oid, yaw, seed)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            dx, dy = _rot2(sx * 0.033, sy * 0.033, yaw)
            out.append(_box((x + dx, y + dy, leg_h), (0.005, 0.005, leg_h), mat, oid, yaw))
    dx, dy = _rot2(0.0, 0.035, yaw)
    out.append(_box((x + dx, y + dy, seat_z + 0.006 + 0.045), (0.04, 0.005, 0.045), mat, oid, yaw, seed + 1))
    return out


def _banana(x, y, yaw, oid, *, seed):
    """Five overlapping ellipsoids along an arc (yaw 0: along x, convex towards +y), thinner at the ends."""
    mat = Material((0.95, 0.8, 0.14), "noise", 0.03, 0.08)
    out = []
    for i in (-2, -1, 0, 1, 2):
        a = math.radians(17.0 * i)
        taper = 1.0 - 0.18 * abs(i)
        dx, dy = _rot2(0.2 * math.sin(a), -0.2 * (1.0 - math.cos(a)), yaw)
        c = (x + dx, y + dy, 0.018 * taper + 0.001)
        out.append(_ell(c, (0.048, 0.02 * taper, 0.018 * taper), mat, oid, -(math.degrees(a) - yaw), 0.0, seed + i))
    return out


def _plate(x, y, yaw, oid, *, seed):
    return [_cyl((x, y, 0.008), 0.11, 0.008, Material((0.93, 0.93, 0.9), "noise", 0.05, 0.03), oid, seed)]


def _bowl(x, y, yaw, oid, *, rgb, seed):
    """A flattened ellipsoid (the rounded underside) whose upper half hides inside a short rim cylinder; the
    cylinder's top cap is the pale inside of the bowl."""
    r = 0.075
    return [_ell((x, y, 0.03), (r, r, 0.03), Material(rgb, "noise", 0.03, 0.06), oid, seed=seed),
            _cyl((x, y, 0.046), r + 0.0005, 0.016, Material(rgb, "noise", 0.03, 0.06, cap_rgb=(0.86, 0.84, 0.78)),
                 oid, seed + 1)]


def _books(x, y, yaw, oid):
    """Three striped boxes, slightly turned against each other; (x, y) is the bottom book's centre."""
    layers = [((0.0, 0.0), 0.016, (0.09, 0.065, 0.016), (0.5, 0.1, 0.12), 10.0),
              ((0.005, 0.005), 0.048, (0.085, 0.06, 0.016), (0.1, 0.16, 0.42), -6.0),
              ((0.0, 0.0), 0.078, (0.08, 0.058, 0.014), (0.1, 0.36, 0.2), 22.0)]
    out = []
    for (ox, oy), z, half, rgb, turn in layers:
        dx, dy = _rot2(ox, oy, yaw)
        out.append(_box((x + dx, y + dy, z), half, Material(rgb, "stripes", 0.004, 0.1), oid, yaw + turn))
    return out


def _orange(x, y, yaw, oid, *, seed):
    return [_sph((x, y, 0.044), 0.045, Material((0.96, 0.52, 0.08), "noise", 0.01, 0.1), oid, seed)]


def _duck(x, y, yaw, oid):
    """Body, head and beak along the yaw direction's negative side; (x, y) is the body's centre."""
    hx, hy = _rot2(-0.025, 0.0, yaw)
    bx, by = _rot2(-0.05, 0.0, yaw)
    return [_ell((x, y, 0.03), (0.045, 0.034, 0.03), Material((0.98, 0.86, 0.12), "noise", 0.04, 0.05), oid, yaw),
            _sph((x + hx, y + hy, 0.072), 0.022, Material((0.98, 0.86, 0.12), "noise", 0.04, 0.05), oid),
            _ell((x + bx, y + by, 0.07), (0.014, 0.009, 0.005), Material((0.95, 0.45, 0.08), "solid"), oid, yaw)]


def _cup(x, y, yaw, oid, *, rgb, seed):
    return [_cyl((x, y, 0.045), 0.03, 0.045, Material(rgb, "noise", 0.03, 0.07, cap_rgb=(0.7, 0.55, 0.2)), oid,
                 seed)]


TABLE_HALF = (0.6, 0.42)  # table top half extents (x, y); the top surface is z = 0
TABLE_MARGIN = 0.06  # random layouts keep every object's footprint this far inside the table edge
LAYOUT_GAP = 0.015  # random layouts: least distance between two objects' bounding circles
_LAYOUT_TRIES = 256  # candidate positions per object and attempt
_LAYOUT_ATTEMPTS = 200  # whole-layout restarts before giving up


def _table_and_floor(table_id: int = 0, floor_id: int = 0) -> list[Primitive]:
    prims = [_box((0.0, 0.0, -0.02), (TABLE_HALF[0], TABLE_HALF[1], 0.02), WOOD, table_id, seed=1)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            prims.append(_box((sx * 0.54, sy * 0.36, -0.04 - 0.36), (0.03, 0.03, 0.36), WOOD, table_id, seed=2))
    prims.append(_box((0.0, 0.0, -0.77), (4.0, 4.0, 0.01), FLOOR, floor_id, seed=3))
    return prims


Builder = Callable[[float, float, float, int], list[Primitive]]


@dataclass(frozen=True)
class TableObject:
    """One object of a table preset: its name, its builder (x, y, yaw_deg, object id) -> primitives, and its
    hand-placed pose (layout 0). (x, y) is the object's pivot: yaw turns the object about the vertical axis
    through it. Rotationally symmetric parts (spheres, upright cylinders) are not turned, only moved."""

    name: str
    build: Builder
    x: float
    y: float
    yaw: float = 0.0


_RED, _GREEN, _BLUE = (0.78, 0.09, 0.07), (0.45, 0.74, 0.16), (0.12, 0.25, 0.75)
_RED_CHAIR = (0.82, 0.15, 0.12)


def table_objects(preset: str) -> list[TableObject]:
    """The objects of a LERF preset in id order (ids 1..K)."""
    if preset in ("table", "table_large"):
        objs = [
            TableObject("red apple", partial(_apple, r=0.05, rgb=_RED, seed=11), -0.28, 0.14),
            TableObject("green apple", partial(_apple, r=0.048, rgb=_GREEN, seed=12), -0.13, 0.27),
            TableObject("yellow banana", partial(_banana, seed=13), 0.0, 0.235),
            TableObject("blue mug", partial(_mug, rgb=_BLUE, seed=15), 0.26, 0.17, 0.0),
            TableObject("red mug", partial(_mug, rgb=(0.8, 0.12, 0.16), seed=16), 0.34, -0.1, -90.0),
            TableObject("white plate", partial(_plate, seed=17), -0.02, -0.1),
            TableObject("stack of books", _books, -0.36, -0.19),
            TableObject("green toy chair", partial(_toy_chair, rgb=(0.2, 0.6, 0.25), seed=18), 0.13, -0.27, 25.0),
        ]
        if preset == "table_large":
            objs += [
                TableObject("red toy chair", partial(_toy_chair, rgb=_RED_CHAIR, seed=19), 0.47, -0.3, -30.0),
                TableObject("orange", partial(_orange, seed=21), 0.13, 0.06),
                TableObject("rubber duck", _duck, -0.2, 0.0),
                TableObject("green cup", partial(_cup, rgb=(0.2, 0.55, 0.32), seed=22), 0.46, 0.12),
            ]
        return objs
    if preset == "table_mixed":
        # names share colour words (red, yellow, blue) across nouns and nouns (apple, mug) across colours
        return [
            TableObject("red apple", partial(_apple, r=0.05, rgb=_RED, seed=11), -0.28, 0.14),
            TableObject("green apple", partial(_apple, r=0.048, rgb=_GREEN, seed=12), -0.13, 0.27),
            TableObject("yellow banana", partial(_banana, seed=13), 0.0, 0.235),
            TableObject("blue mug", partial(_mug, rgb=_BLUE, seed=15), 0.26, 0.17, 0.0),
            TableObject("yellow mug", partial(_mug, rgb=(0.93, 0.7, 0.05), seed=31), 0.36, -0.12, -90.0),
            TableObject("blue bowl", partial(_bowl, rgb=(0.25, 0.55, 0.9), seed=32), 0.16, 0.0),
            TableObject("white plate", partial(_plate, seed=17), -0.02, -0.1),
            TableObject("stack of books", _books, -0.36, -0.19),
            TableObject("red toy chair", partial(_toy_chair, rgb=_RED_CHAIR, seed=19), 0.13, -0.27, 25.0),
        ]
    raise ValueError(f"unknown table preset {preset!r}")


def footprint_radius(prims: list[Primitive], x: float, y: float, n_dirs: int = 720) -> float:
    """Radius of a circle about (x, y) that contains the vertical projection of every primitive (an upper bound:
    the largest support value over n_dirs horizontal directions, divided by cos(pi / n_dirs))."""
    a = np.arange(n_dirs) * (2.0 * math.pi / n_dirs)
    u = np.stack([np.cos(a), np.sin(a), np.zeros(n_dirs)], axis=1)  # [D, 3] world directions
    best = np.full(n_dirs, -np.inf)
    for p in prims:
        v = u @ p.R  # [D, 3] the directions in the primitive's frame (rows of R^T u)
        s = p.s
        if p.kind == "box":
            h = np.abs(v) @ s
        elif p.kind == "ellipsoid":
            h = np.linalg.norm(v * s, axis=1)
        elif p.kind == "cylinder":
            h = s[0] * np.hypot(v[:, 0], v[:, 1]) + s[2] * np.abs(v[:, 2])
        else:
            raise ValueError(f"unknown primitive kind {p.kind!r}")
        best = np.maximum(best, (p.center[0] - x) * u[:, 0] + (p.center[1] - y) * u[:, 1] + h)
    return float(best.max() / math.cos(math.pi / n_dirs))


def random_placements(layout: int, radii: list[float]) -> list[tuple[float, float, float]]:
    """Seeded placement of objects with bounding circles `radii` on the table top -> (x, y, yaw_deg) per object.

    Rejection sampling, largest object first: each centre is uniform over the part of the top that keeps its
    circle TABLE_MARGIN inside the edge, and is accepted when it clears every placed circle by LAYOUT_GAP; when
    an object finds no place in _LAYOUT_TRIES candidates, the whole layout starts over. The random stream is
    seeded from `layout` alone, so one layout number is one placement for a given list of radii.
    """
    rng = np.random.default_rng([layout, 101])
    n = len(radii)
    r = np.asarray(radii, dtype=np.float64)
    lim = np.stack([TABLE_HALF[0] - TABLE_MARGIN - r, TABLE_HALF[1] - TABLE_MARGIN - r], axis=1)  # [n, 2]
    if n and lim.min() < 0:
        _bad_layout(layout, f"an object of footprint radius {r.max():.3f} m does not fit on the table")
    order = sorted(range(n), key=lambda i: (-radii[i], i))
    for _ in range(_LAYOUT_ATTEMPTS):
        xy = np.zeros((n, 2))
        yaw = np.zeros(n)
        placed: list[int] = []
        for i in order:
            cand = rng.uniform(-1.0, 1.0, size=(_LAYOUT_TRIES, 2)) * lim[i]  # [T, 2]
            ok = np.ones(_LAYOUT_TRIES, bool)
            if placed:
                d = np.linalg.norm(cand[:, None, :] - xy[placed][None], axis=2)  # [T, P]
                ok = (d >= r[i] + r[placed] + LAYOUT_GAP).all(axis=1)
            if not ok.any():
                break
            xy[i] = cand[int(np.argmax(ok))]
            yaw[i] = rng.uniform(0.0, 360.0)
            placed.append(i)
        else:
            return [(float(xy[i, 0]), float(xy[i, 1]), float(yaw[i])) for i in range(n)]
    _bad_layout(layout, f"found no overlap-free placement of {n} objects in {_LAYOUT_ATTEMPTS} attempts")
    raise AssertionError("unreachable")


def _bad_layout(layout: int, why: str) -> None:
    raise ParamError(f"synth config field 'layout': {why}, got {layout!r}")


def object_radii(objs: list[TableObject]) -> list[float]:
    """Bounding-circle radius of each object about its pivot (yaw-independent: the parts turn rigidly)."""
    return [footprint_radius(o.build(0.0, 0.0, 0.0, k), 0.0, 0.0) for k, o in enumerate(objs, start=1)]


def table_poses(preset: str, layout: int = 0) -> list[tuple[float, float, float]]:
    """(x, y, yaw_deg) of each object: the hand-placed poses for layout 0, else random_placements(layout)."""
    objs = table_objects(preset)
    if layout == 0:
        return [(o.x, o.y, o.yaw) for o in objs]
    return random_placements(layout, object_radii(objs))


def table_scene(preset: str = "table", layout: int = 0) -> SceneGeometry:
    """The objects of a LERF preset ('table' 8, 'table_large' 12, 'table_mixed' 9) on a wooden table over a
    tiled floor, hand-placed (layout 0) or in seeded random layout number `layout` >= 1."""
    objs = table_objects(preset)
    poses = table_poses(preset, layout)
    # the table and the floor are segmented (SAM would mask them) but not annotated as queries
    n = len(objs)
    prims = _table_and_floor(n + 1, n + 2)
    names: dict[int, str] = {}
    for k, (o, (x, y, yaw)) in enumerate(zip(objs, poses), start=1):
        names[k] = o.name
        prims += o.build(x, y, yaw, k)
    return SceneGeometry(prims=prims, names=names, stuff={n + 1: "wooden table", n + 2: "tiled floor"})


ROOM = (5.0, 4.0, 2.6)  # x, y, height


def room_scene() -> SceneGeometry:
    """A ScanNet-like bedroom of boxes: 4 walls, floor, bed, 2 chairs, table, door, and an unannotated box."""
    X, Y, Z = ROOM
    wall = Material((0.86, 0.82, 0.74), "noise", 0.5, 0.05)
    objs: list[tuple[str, list[Primitive]]] = [
        ("floor", [_box((X / 2, Y / 2, -0.05), (X / 2, Y / 2, 0.05),
                        Material((0.55, 0.38, 0.22), "wood", 0.15, 0.15), seed=1, faces=("+z",))]),
        ("wall", [_box((-0.05, Y / 2, Z / 2), (0.05, Y / 2, Z / 2), wall, seed=2, faces=("+x",))]),
        ("wall", [_box((X + 0.05, Y / 2, Z / 2), (0.05, Y / 2, Z / 2), wall, seed=3, faces=("-x",))]),
        ("wall", [_box((X / 2, -0.05, Z / 2), (X / 2 + 0.1, 0.05, Z / 2), wall, seed=4, faces=("+y",))]),
        ("wall", [_box((X / 2, Y + 0.05, Z / 2), (X / 2 + 0.1, 0.05, Z / 2), wall, seed=5, faces=("-y",))]),
        ("door", [_box((4.05, Y - 0.015, 1.05), (0.45, 0.015, 1.05), Material((0.45, 0.27, 0.14), "wood", 0.08, 0.12),
                       seed=6, faces=("-y", "+x", "-x", "+z"))]),
        ("bed", [
            _box((1.2, 2.95, 0.175), (1.0, 0.95, 0.175), Material((0.4, 0.26, 0.16), "wood", 0.1, 0.1), seed=7,
                 faces=("+x", "-x", "-y", "+z")),
            _box((1.2, 2.95, 0.45), (0.96, 0.91, 0.1), Material((0.25, 0.4, 0.7), "noise", 0.2, 0.1), seed=8,
                 faces=("+x", "-x", "-y", "+z")),
        ]),
        ("table", _legged((3.4, 1.0), (0.6, 0.4), 0.74, Material((0.7, 0.6, 0.45), "wood", 0.06, 0.12), 9)),
        ("chair", _chair((3.4, 0.35), 0.0)),
        ("chair", _chair((2.55, 1.0), -90.0)),
        ("box", [_box((4.5, 2.4, 0.2), (0.2, 0.25, 0.2), Material((0.7, 0.55, 0.35), "noise", 0.1, 0.1), seed=12,
                      faces=("+x", "-x", "+y", "-y", "+z"))]),
    ]
    prims: list[Primitive] = []
    names: dict[int, str] = {}
    for k, (name, ps) in enumerate(objs, start=1):
        names[k] = name
        prims += [Primitive(p.kind, p.center, p.size, p.material, k, p.rot, p.tex_seed, p.mesh_faces) for p in ps]
    return SceneGeometry(prims=prims, names=names, background=(0.95, 0.95, 0.97), light_dir=(0.3, 0.5, 0.8),
                         ambient=0.5)


def _legged(xy, half_xy, height, mat, seed, yaw=0.0) -> list[Primitive]:
    x, y = xy
    hx, hy = half_xy
    top = 0.025
    out = [_box((x, y, height - top), (hx, hy, top), mat, yaw=yaw, seed=seed, faces=("+x", "-x", "+y", "-y", "+z",
                                                                                       "-z"))]
    leg = (height - 2 * top) / 2
    for sx in (-1, 1):
        for sy in (-1, 1):
            dx, dy = _rot2(sx * (hx - 0.04), sy * (hy - 0.04), yaw)
            out.append(_box((x + dx, y + dy, leg), (0.025, 0.025, leg), mat, yaw=yaw, seed=seed,
                            faces=("+x", "-x", "+y", "-y")))
    return out


def _chair(xy, yaw) -> list[Primitive]:
    mat = Material((0.3, 0.3, 0.34), "noise", 0.1, 0.08)
    out = _legged(xy, (0.22, 0.22), 0.46, mat, 10, yaw)
    dx, dy = _rot2(0.0, -0.2, yaw)
    out.append(_box((xy[0] + dx, xy[1] + dy, 0.46 + 0.25), (0.22, 0.02, 0.25), mat, yaw=yaw, seed=11,
                    faces=("+x", "-x", "+y", "-y", "+z")))
    return out


LERF_PRESETS = ("table", "table_large", "table_mixed")


def build_scene(preset: str, layout: int = 0) -> SceneGeometry:
    """The scene of a preset; `layout` (LERF presets only) picks the object placement, 0 = hand-placed."""
    if preset in LERF_PRESETS:
        return table_scene(preset, layout)
    if preset == "room":
        if layout != 0:
            raise ValueError("the room preset has one layout")  # SynthConfig.validate rejects it before this
        return room_scene()
    raise ValueError(f"unknown scene preset {preset!r}")  # SynthConfig.validate rejects it before this
