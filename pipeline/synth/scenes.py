"""Scene presets: a textured table with everyday objects (LERF kind) and a furnished room (ScanNet kind).

Object names deliberately share words ("red apple" / "red mug" / "red toy chair", "green apple" / "green toy
chair") so that open-vocabulary queries have near-miss distractors. Table top at z = 0, world z up, metres.
"""

from __future__ import annotations

import math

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


def _apple(x, y, r, rgb, oid, seed):
    return [_sph((x, y, r * 0.96), r, Material(rgb, "noise", 0.03, 0.12), oid, seed),
            _cyl((x, y, r * 1.9 + 0.006), 0.004, 0.008, BROWN, oid)]


def _mug(x, y, rgb, oid, handle_yaw, seed):
    r, hh = 0.042, 0.05
    hx, hy = _rot2(r + 0.016, 0.0, handle_yaw)
    mat = Material(rgb, "noise", 0.04, 0.07, cap_rgb=(0.24, 0.13, 0.06))
    return [_cyl((x, y, hh), r, hh, mat, oid, seed),
            _box((x + hx, y + hy, hh), (0.018, 0.006, 0.03), Material(rgb, "solid"), oid, handle_yaw)]


def _toy_chair(x, y, rgb, oid, yaw, seed):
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


def _banana(x, y, oid, seed):
    """Five overlapping ellipsoids along an arc (convex towards +y), thinner at the ends."""
    mat = Material((0.95, 0.8, 0.14), "noise", 0.03, 0.08)
    out = []
    for i in (-2, -1, 0, 1, 2):
        a = math.radians(17.0 * i)
        taper = 1.0 - 0.18 * abs(i)
        c = (x + 0.2 * math.sin(a), y - 0.2 * (1.0 - math.cos(a)), 0.018 * taper + 0.001)
        out.append(_ell(c, (0.048, 0.02 * taper, 0.018 * taper), mat, oid, -math.degrees(a), 0.0, seed + i))
    return out


def _table_and_floor(table_id: int = 0, floor_id: int = 0) -> list[Primitive]:
    prims = [_box((0.0, 0.0, -0.02), (0.6, 0.42, 0.02), WOOD, table_id, seed=1)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            prims.append(_box((sx * 0.54, sy * 0.36, -0.04 - 0.36), (0.03, 0.03, 0.36), WOOD, table_id, seed=2))
    prims.append(_box((0.0, 0.0, -0.77), (4.0, 4.0, 0.01), FLOOR, floor_id, seed=3))
    return prims


def table_scene(large: bool = False) -> SceneGeometry:
    """8 objects ('table') or 12 objects ('table_large') on a wooden table over a tiled floor."""
    objs: list[tuple[str, list[Primitive]]] = [
        ("red apple", _apple(-0.28, 0.14, 0.05, (0.78, 0.09, 0.07), 1, 11)),
        ("green apple", _apple(-0.13, 0.27, 0.048, (0.45, 0.74, 0.16), 2, 12)),
        ("yellow banana", _banana(0.0, 0.235, 3, 13)),
        ("blue mug", _mug(0.26, 0.17, (0.12, 0.25, 0.75), 4, 0.0, 15)),
        ("red mug", _mug(0.34, -0.1, (0.8, 0.12, 0.16), 5, -90.0, 16)),
        ("white plate", [_cyl((-0.02, -0.1, 0.008), 0.11, 0.008, Material((0.93, 0.93, 0.9), "noise", 0.05, 0.03), 6,
                              17)]),
        ("stack of books", [
            _box((-0.36, -0.19, 0.016), (0.09, 0.065, 0.016), Material((0.5, 0.1, 0.12), "stripes", 0.004, 0.1), 7, 10),
            _box((-0.355, -0.185, 0.048), (0.085, 0.06, 0.016), Material((0.1, 0.16, 0.42), "stripes", 0.004, 0.1), 7,
                 -6),
            _box((-0.36, -0.19, 0.078), (0.08, 0.058, 0.014), Material((0.1, 0.36, 0.2), "stripes", 0.004, 0.1), 7, 22),
        ]),
        ("green toy chair", _toy_chair(0.13, -0.27, (0.2, 0.6, 0.25), 8, 25.0, 18)),
    ]
    if large:
        objs += [
            ("red toy chair", _toy_chair(0.47, -0.3, (0.82, 0.15, 0.12), 9, -30.0, 19)),
            ("orange", [_sph((0.13, 0.06, 0.044), 0.045, Material((0.96, 0.52, 0.08), "noise", 0.01, 0.1), 10, 21)]),
            ("rubber duck", [
                _ell((-0.2, 0.0, 0.03), (0.045, 0.034, 0.03), Material((0.98, 0.86, 0.12), "noise", 0.04, 0.05), 11),
                _sph((-0.225, 0.0, 0.072), 0.022, Material((0.98, 0.86, 0.12), "noise", 0.04, 0.05), 11),
                _ell((-0.25, 0.0, 0.07), (0.014, 0.009, 0.005), Material((0.95, 0.45, 0.08), "solid"), 11),
            ]),
            ("green cup", [_cyl((0.46, 0.12, 0.045), 0.03, 0.045,
                                Material((0.2, 0.55, 0.32), "noise", 0.03, 0.07, cap_rgb=(0.7, 0.55, 0.2)), 12, 22)]),
        ]
    # the table and the floor are segmented (SAM would mask them) but not annotated as queries
    n = len(objs)
    prims = _table_and_floor(n + 1, n + 2)
    names: dict[int, str] = {}
    for k, (name, ps) in enumerate(objs, start=1):
        assert all(p.object_id == k for p in ps), name  # internal consistency of the preset, not user input
        names[k] = name
        prims += ps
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


def build_scene(preset: str) -> SceneGeometry:
    if preset == "table":
        return table_scene(large=False)
    if preset == "table_large":
        return table_scene(large=True)
    if preset == "room":
        return room_scene()
    raise ValueError(f"unknown scene preset {preset!r}")  # SynthConfig.validate rejects it before this
