"""The Gaussian parameter set: one `torch.nn.ParameterDict` with a row per Gaussian in every tensor.

Keeping *every* per-Gaussian tensor (the separate semantic opacity included) in the one ParameterDict, each with
its own single-group optimizer, is what lets gsplat's `DefaultStrategy` duplicate/split/prune them all in step:
its ops iterate over the dict's keys. A later per-Gaussian tensor (e.g. LD features for the "w/o GFF" ablation)
only has to be added to the dict (and given an optimizer) to be carried along the same way.

Stored (raw) parameterisation, as in 3DGS/gsplat:
  means [N,3] world; quats [N,4] wxyz (unnormalised); scales [N,3] log; opacities [N] logit;
  sh0 [N,1,3] SH DC; shN [N,K-1,3] higher SH bands (K = (sh_degree+1)^2); sem_opacities [N] logit (alpha^s_i).
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.neighbors import NearestNeighbors

from pipeline.core.errors import InputError
from pipeline.core.progress import log

SH_C0 = 0.28209479177387814
GAUSSIAN_KEYS = ("means", "quats", "scales", "opacities", "sh0", "shN", "sem_opacities")
# Per-Gaussian tensors present only in some configurations: ld_features [N, L, d] (the "w/o GFF" ablation's
# independent LD feature per Gaussian, stage1.ablation.feature_source = per_gaussian).
OPTIONAL_KEYS = ("ld_features",)


def param_keys(params) -> tuple[str, ...]:  # noqa: ANN001 - any mapping of per-Gaussian tensors
    """GAUSSIAN_KEYS plus the optional keys present in `params`, in a fixed order."""
    return GAUSSIAN_KEYS + tuple(k for k in OPTIONAL_KEYS if k in params)


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in [0,1] -> SH DC coefficient (the colour a DC-only Gaussian renders)."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    """SH DC [..., 3] -> view-independent RGB (0.28209479 * sh0 + 0.5); not clamped."""
    return sh0 * SH_C0 + 0.5


def camera_centres(w2c: np.ndarray) -> np.ndarray:
    """World-space camera centres c = -R^T t from world-to-camera matrices [V,4,4] -> [V,3]."""
    w2c = np.asarray(w2c, dtype=np.float64)
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    return -np.einsum("vji,vj->vi", R, t)  # [V, 3]


def scene_scale_from_cameras(w2c: np.ndarray) -> float:
    """3DGS/gsplat scene scale: 1.1 x the largest distance of a camera centre from the centres' mean.

    It scales the means learning rate and the strategy's 3D size thresholds. With one camera (radius 0)
    it falls back to 1.0 so the learning rate never becomes zero.
    """
    c = camera_centres(w2c)
    radius = float(np.linalg.norm(c - c.mean(0), axis=1).max()) if len(c) else 0.0
    return 1.1 * radius if radius > 1e-8 else 1.0


def knn_mean_dist(xyz: np.ndarray, k: int = 3, fallback: float = 0.01) -> np.ndarray:
    """RMS distance of each point to its k nearest other points (gsplat's init scale), float32 [N].

    Uses a KD-tree (O(N log N); a chunked `torch.cdist` reference is in the tests). Squared distances are
    clamped at 1e-7 like 3DGS so duplicated points get a tiny but finite log-scale. With fewer than two points
    there are no neighbours and every point gets `fallback`.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    kk = min(k, n - 1)
    if kk < 1:
        return np.full(n, fallback, np.float32)
    nn = NearestNeighbors(n_neighbors=kk + 1, algorithm="kd_tree").fit(xyz)
    dist, idx = nn.kneighbors(xyz)  # [N, kk+1], self (or a duplicate at distance 0) first
    d2 = np.maximum(dist[:, 1:] ** 2, 1e-7)
    return np.sqrt(d2.mean(1)).astype(np.float32)


def random_points_in_frusta(K: np.ndarray, w2c: np.ndarray, width: int, height: int, n: int,
                            near: float, far: float, generator: torch.Generator) -> np.ndarray:
    """`n` points uniformly inside the views' frusta: a uniform random view, pixel, and depth in [near, far].

    Used when there are no sparse points (e.g. a scene without SfM points). Depth is uniform (not volume
    uniform) so near content is not starved. Returns float32 [n, 3] world coordinates.
    """
    V = len(K)
    v = torch.randint(0, V, (n,), generator=generator)  # [n]
    u = torch.rand(n, generator=generator, dtype=torch.float64) * width  # [n] pixel x
    w = torch.rand(n, generator=generator, dtype=torch.float64) * height  # [n] pixel y
    z = near + torch.rand(n, generator=generator, dtype=torch.float64) * (far - near)  # [n]
    Kt = torch.as_tensor(np.asarray(K, np.float64))[v]  # [n, 3, 3]
    c2w = torch.linalg.inv(torch.as_tensor(np.asarray(w2c, np.float64)))[v]  # [n, 4, 4]
    x_cam = (u - Kt[:, 0, 2]) / Kt[:, 0, 0] * z
    y_cam = (w - Kt[:, 1, 2]) / Kt[:, 1, 1] * z
    p_cam = torch.stack([x_cam, y_cam, z], -1)  # [n, 3]
    p_world = torch.einsum("nij,nj->ni", c2w[:, :3, :3], p_cam) + c2w[:, :3, 3]
    return p_world.numpy().astype(np.float32)


EXTENT_LIMIT = 1000.0  # x scene scale: SfM points farther from the cameras' centre are outliers (1e30, ...)


def bound_extent(points_xyz: np.ndarray, points_rgb: np.ndarray, w2c: np.ndarray, *, frozen: bool = False,
                 limit: float = EXTENT_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Drop (with a warning) the points farther than `limit` x the scene scale from the cameras' mean centre.

    Such points (a degenerate triangulation, a 1e30 written by a broken tool) would set the 3-NN init scales and
    the densification thresholds of a scene millions of times larger. The demo scenes' farthest point is ~6x.
    With frozen points (Gaussian i is point i) nothing may be dropped, so that is an error instead."""
    xyz = np.asarray(points_xyz, np.float64)  # [P, 3]
    if not len(xyz):
        return points_xyz, points_rgb
    bound = limit * scene_scale_from_cameras(w2c)
    dist = np.linalg.norm(xyz - camera_centres(w2c).mean(0), axis=1)  # [P]
    far = dist > bound
    if not far.any():
        return points_xyz, points_rgb
    msg = (f"{int(far.sum())} of {len(xyz)} sparse points lie beyond {bound:.3g} ({limit:g} x the scene scale) "
           f"from the cameras' centre (the farthest at {float(dist.max()):.3g})")
    if frozen:
        raise InputError(f"views.zarr points_xyz: {msg}; with stage1.appearance.frozen_points every point is a "
                         "Gaussian, so remove them from the model")
    log(f"stage1: warning: {msg}; dropped")
    return np.asarray(points_xyz)[~far], np.asarray(points_rgb)[~far]


def initial_points(points_xyz: np.ndarray, points_rgb: np.ndarray, K: np.ndarray, w2c: np.ndarray,
                   width: int, height: int, n_random: int, depth_range: tuple[float, float],
                   generator: torch.Generator, *, frozen: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The points to initialise from: the sparse SfM points within the bounded extent (`bound_extent`), or
    (with none, and only when `n_random` > 0 asks for it) random points in the frusta.

    `depth_range` is in world units (the trainer passes fractions of the scene scale). Random points get
    random colours, as gsplat's random init does. Returns (xyz float32 [P,3], rgb float32 [P,3] in [0,1]).
    """
    points_xyz, points_rgb = bound_extent(points_xyz, points_rgb, w2c, frozen=frozen)
    if len(points_xyz) > 0:
        return (np.asarray(points_xyz, np.float32), np.asarray(points_rgb, np.float32) / 255.0)
    if n_random <= 0:
        raise InputError("views.zarr points_xyz: the model has no sparse points (within the scene's extent); set "
                         "stage1.appearance.random_init_points (e.g. 100000) to start from random Gaussians in the "
                         "view frusta")
    near, far = depth_range
    log(f"stage1: no sparse points; initialising {n_random} random Gaussians uniformly in the {len(K)} "
        f"view frusta, depth [{near:.3g}, {far:.3g}]")
    xyz = random_points_in_frusta(K, w2c, width, height, n_random, near, far, generator)
    rgb = torch.rand(n_random, 3, generator=generator).numpy()
    return xyz, rgb


def init_gaussians(xyz: np.ndarray, rgb: np.ndarray, *, sh_degree: int, init_opacity: float = 0.1,
                   init_sem_opacity: float = 0.1, init_scale: float = 1.0, frozen_means: bool = False,
                   scale_fallback: float = 0.01, device: torch.device | str = "cpu") -> torch.nn.ParameterDict:
    """Gaussians at the given points (one per point, in order): SH DC from rgb, isotropic scale from 3-NN,
    identity rotation, opacity / semantic opacity `init_opacity` / `init_sem_opacity` (stored as logits).

    frozen_means: `means` is kept in the dict (so shapes stay uniform) but with requires_grad=False; the
    trainer leaves it out of the optimizers and never densifies, so Gaussian i stays point i.
    """
    n = len(xyz)
    dist = knn_mean_dist(xyz, fallback=scale_fallback)  # [N]
    K = (sh_degree + 1) ** 2
    means = torch.as_tensor(np.asarray(xyz, np.float32))
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0  # identity, wxyz
    scales = torch.log(torch.as_tensor(dist) * init_scale)[:, None].repeat(1, 3)  # [N, 3]
    sh0 = rgb_to_sh(torch.as_tensor(np.asarray(rgb, np.float32)))[:, None, :]  # [N, 1, 3]
    shN = torch.zeros(n, K - 1, 3)
    opac = torch.logit(torch.full((n,), float(init_opacity)))
    sem = torch.logit(torch.full((n,), float(init_sem_opacity)))
    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opac, "sh0": sh0, "shN": shN,
               "sem_opacities": sem}
    return _to_params(tensors, frozen_means, device)


def _to_params(tensors: dict[str, torch.Tensor], frozen_means: bool,
               device: torch.device | str) -> torch.nn.ParameterDict:
    return torch.nn.ParameterDict({
        # clone: the Parameter must never alias the caller's numpy arrays (Adam updates it in place)
        k: torch.nn.Parameter(tensors[k].to(device=device, dtype=torch.float32).clone(),
                              requires_grad=not (frozen_means and k == "means"))
        for k in param_keys(tensors)})


def gaussians_to_numpy(params: torch.nn.ParameterDict) -> dict[str, np.ndarray]:
    """The raw parameters as float32 numpy arrays (what stage 1 stores)."""
    return {k: params[k].detach().cpu().numpy().astype(np.float32, copy=True) for k in param_keys(params)}


def gaussians_from_numpy(arrays: dict[str, np.ndarray], device: torch.device | str = "cpu",
                         frozen_means: bool = False, source: str = "gaussians") -> torch.nn.ParameterDict:
    """Rebuild the ParameterDict from stored arrays, checking keys and row counts (InputError names the key)."""
    missing = [k for k in GAUSSIAN_KEYS if k not in arrays]
    if missing:
        raise InputError(f"{source}: missing Gaussian field '{missing[0]}'")
    n = len(arrays["means"])
    want = {"means": (3,), "quats": (4,), "scales": (3,), "opacities": (), "sh0": (1, 3), "sem_opacities": ()}
    for k in GAUSSIAN_KEYS:
        a = arrays[k]
        shape_ok = a.shape[1:] == want[k] if k in want else (a.ndim == 3 and a.shape[2] == 3)
        if len(a) != n or not shape_ok:
            raise InputError(f"{source}: Gaussian field '{k}' has shape {tuple(a.shape)}, expected {n} rows")
    if "ld_features" in arrays and (arrays["ld_features"].ndim != 3 or len(arrays["ld_features"]) != n):
        raise InputError(f"{source}: Gaussian field 'ld_features' has shape {tuple(arrays['ld_features'].shape)}, "
                         f"expected [{n}, L, d]")
    return _to_params({k: torch.as_tensor(np.asarray(arrays[k])) for k in param_keys(arrays)}, frozen_means,
                      device)
