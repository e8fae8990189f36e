"""Analytic primitives and vectorised ray intersection (numpy, float64), with a per-ray scalar reference.

Every primitive lives in its own local frame: world point p = rot @ q + center. Kinds:
  "ellipsoid": size = semi-axes (a, b, c); a sphere is a == b == c.
  "box":       size = half extents.
  "cylinder":  size = (r, r, h), radius r, half height h along local z, capped at z = +-h.
Ray distances t are along unit world directions; misses are +inf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

EPS_T = 1e-9  # hits closer than this (behind or at the origin) are ignored


@dataclass(frozen=True)
class Material:
    """Albedo model of a surface: base colour (linear 0..1) modulated by a procedural pattern of local coords."""

    rgb: tuple[float, float, float]
    pattern: str = "noise"  # "solid" | "noise" | "wood" | "checker" | "stripes"
    scale: float = 0.05  # pattern wavelength (metres)
    amp: float = 0.08  # pattern strength
    cap_rgb: tuple[float, float, float] | None = None  # cylinders: colour of the top cap (coffee in a mug)


@dataclass(frozen=True)
class Primitive:
    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    material: Material
    object_id: int = 0  # 0 = table / floor / background
    rot: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # local -> world
    tex_seed: int = 0  # decorrelates the noise pattern of otherwise identical materials
    mesh_faces: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z", "-z")  # [scannet] box faces that get vertices

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rot, dtype=np.float64)  # [3, 3]

    @property
    def c(self) -> np.ndarray:
        return np.asarray(self.center, dtype=np.float64)  # [3]

    @property
    def s(self) -> np.ndarray:
        return np.asarray(self.size, dtype=np.float64)  # [3]

    def bound_radius(self) -> float:
        s = self.s
        if self.kind == "box":
            return float(np.linalg.norm(s))
        if self.kind == "cylinder":
            return float(math.hypot(s[0], s[2]))
        return float(s.max())


def rot_zyx(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> tuple[tuple[float, ...], ...]:
    """Rotation Rz(yaw) @ Ry(pitch) @ Rx(roll) as a nested tuple (hashable, for frozen dataclasses)."""
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    m = rz @ ry @ rx
    return tuple(tuple(float(x) for x in row) for row in m)


def rowmul(a: np.ndarray, M: np.ndarray) -> np.ndarray:
    """a @ M for a [..., k] and a small M [k, m], as k broadcast multiply-adds.

    Deliberately not BLAS: OpenBLAS spins up threads for these skinny products, which is several times slower on
    a loaded 2-core machine and makes the result depend on the thread count.
    """
    out = a[..., 0, None] * M[0]
    for k in range(1, M.shape[0]):
        out = out + a[..., k, None] * M[k]
    return out


def to_local(prim: Primitive, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays -> local frame. o [3] or [N, 3], d [N, 3] -> (ol, dl) with row-vector convention q = (p - c) R."""
    R = prim.R
    return rowmul(o - prim.c, R), rowmul(d, R)


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Nearest positive hit distance of each ray, +inf on a miss. o [3] or [N, 3], d [N, 3] unit -> t [N].

    A shared origin (all rays of one camera) stays a [3] vector, so the per-ray work is on d only.
    """
    ol, dl = to_local(prim, o, d)
    cols_o = [ol[..., k] for k in range(3)]  # scalars (shared origin) or [N]
    cols_d = [np.ascontiguousarray(dl[:, k]) for k in range(3)]  # [N] each
    if prim.kind == "ellipsoid":
        return _hit_ellipsoid(cols_o, cols_d, prim.s)
    if prim.kind == "box":
        return _hit_box(cols_o, cols_d, prim.s)
    if prim.kind == "cylinder":
        return _hit_cylinder(cols_o, cols_d, float(prim.s[0]), float(prim.s[2]))
    raise ValueError(f"unknown primitive kind {prim.kind!r}")


def _hit_ellipsoid(o: list, d: list, axes: np.ndarray) -> np.ndarray:
    os_ = [o[k] / axes[k] for k in range(3)]  # unit-sphere space; t is unchanged by the scaling
    ds = [d[k] / axes[k] for k in range(3)]
    a = ds[0] * ds[0] + ds[1] * ds[1] + ds[2] * ds[2]  # [N]
    b = os_[0] * ds[0] + os_[1] * ds[1] + os_[2] * ds[2]
    c = os_[0] * os_[0] + os_[1] * os_[1] + os_[2] * os_[2] - 1.0
    disc = b * b - a * c
    ok = disc >= 0.0
    sq = np.sqrt(np.where(ok, disc, 0.0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = np.where(t0 > EPS_T, t0, t1)
    return np.where(ok & (t > EPS_T), t, np.inf)


def _hit_box(o: list, d: list, half: np.ndarray) -> np.ndarray:
    tn = np.full(d[0].shape, -np.inf)
    tf = np.full(d[0].shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / d[k]  # +-inf where the ray is parallel to the slab
            t1 = (-half[k] - o[k]) * inv
            t2 = (half[k] - o[k]) * inv
            # parallel and inside: (-inf, inf); parallel and outside: both the same infinity -> empty.
            # fmin/fmax drop the nan of 0*inf (origin exactly on the slab plane).
            np.fmax(tn, np.fmin(t1, t2), out=tn)
            np.fmin(tf, np.fmax(t1, t2), out=tf)
    t = np.where(tn > EPS_T, tn, tf)
    return np.where((tn <= tf) & (t > EPS_T), t, np.inf)


def _hit_cylinder(o: list, d: list, r: float, h: float) -> np.ndarray:
    ox, oy, oz = o
    dx, dy, dz = d
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    ok = (disc >= 0.0) & (a > 0.0)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        best = np.full(dx.shape, np.inf)
        for ts in ((-b - sq) / a, (-b + sq) / a):  # side wall, both roots (inner root matters from inside)
            z = oz + ts * dz
            good = ok & (ts > EPS_T) & (np.abs(z) <= h)
            best = np.where(good & (ts < best), ts, best)
        for zc in (-h, h):  # caps
            tc = (zc - oz) / dz
            x, y = ox + tc * dx, oy + tc * dy
            good = (dz != 0.0) & (tc > EPS_T) & (x * x + y * y <= r * r)
            best = np.where(good & (tc < best), tc, best)
    return best


def local_normal(prim: Primitive, q: np.ndarray) -> np.ndarray:
    """Outward unit normal in the local frame at local surface points q [N, 3] -> [N, 3]."""
    s = prim.s
    if prim.kind == "ellipsoid":
        n = q / (s * s)
    elif prim.kind == "box":
        rel = np.abs(q) / s  # the face whose coordinate is at its bound
        ax = np.argmax(rel, axis=1)
        n = np.zeros_like(q)
        n[np.arange(len(q)), ax] = np.sign(q[np.arange(len(q)), ax])
    elif prim.kind == "cylinder":
        r, h = s[0], s[2]
        side = np.abs(np.abs(q[:, 2]) - h) > 1e-9 * max(1.0, h)
        side |= (q[:, 0] ** 2 + q[:, 1] ** 2) > (r * r) * (1 - 1e-9)  # rim pixels count as side
        n = np.where(side[:, None], np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], 1),
                     np.stack([np.zeros(len(q)), np.zeros(len(q)), np.sign(q[:, 2])], 1))
    else:
        raise ValueError(f"unknown primitive kind {prim.kind!r}")
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


# ---------------------------------------------------------------- slow, obvious reference (one ray at a time)

def intersect_ref(prim: Primitive, o: np.ndarray, d: np.ndarray) -> float:
    """Scalar reference of `intersect` for one ray (tests compare it against the vectorised path)."""
    q = [float(x) for x in (o - prim.c) @ prim.R]
    v = [float(x) for x in d @ prim.R]
    s = [float(x) for x in prim.s]
    cands: list[float] = []
    if prim.kind == "ellipsoid":
        qs = [q[i] / s[i] for i in range(3)]
        vs = [v[i] / s[i] for i in range(3)]
        a = sum(x * x for x in vs)
        b = sum(qs[i] * vs[i] for i in range(3))
        c = sum(x * x for x in qs) - 1.0
        disc = b * b - a * c
        if disc >= 0:
            cands += [(-b - math.sqrt(disc)) / a, (-b + math.sqrt(disc)) / a]
    elif prim.kind == "box":
        lo, hi = -math.inf, math.inf
        for i in range(3):
            if v[i] == 0.0:
                if abs(q[i]) > s[i]:
                    return math.inf
                continue
            t1, t2 = (-s[i] - q[i]) / v[i], (s[i] - q[i]) / v[i]
            lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
        if lo <= hi:
            cands += [lo, hi]
    elif prim.kind == "cylinder":
        r, h = s[0], s[2]
        a = v[0] ** 2 + v[1] ** 2
        b = q[0] * v[0] + q[1] * v[1]
        c = q[0] ** 2 + q[1] ** 2 - r * r
        if a > 0 and b * b - a * c >= 0:
            for t in ((-b - math.sqrt(b * b - a * c)) / a, (-b + math.sqrt(b * b - a * c)) / a):
                if abs(q[2] + t * v[2]) <= h:
                    cands.append(t)
        if v[2] != 0:
            for zc in (-h, h):
                t = (zc - q[2]) / v[2]
                if (q[0] + t * v[0]) ** 2 + (q[1] + t * v[1]) ** 2 <= r * r:
                    cands.append(t)
    good = [t for t in cands if t > EPS_T]
    return min(good) if good else math.inf


@dataclass
class SceneGeometry:
    """A list of primitives plus the names of the objects their ids refer to (id 0 = no object)."""

    prims: list[Primitive]
    names: dict[int, str] = field(default_factory=dict)  # object id -> name, ascending ids 1..K
    # surfaces that get oracle masks and names (as SAM would segment them) but no label/*.json annotation
    stuff: dict[int, str] = field(default_factory=dict)

    @property
    def all_names(self) -> dict[int, str]:
        return {**self.names, **self.stuff}
    background: tuple[float, float, float] = (0.86, 0.88, 0.92)
    light_dir: tuple[float, float, float] = (0.45, -0.35, 0.82)
    ambient: float = 0.38
