"""EWA projection of 3D Gaussians to the image plane, with gsplat 1.5.3's exact culling and radii.

This mirrors `projection_ewa_3dgs_fused_fwd_kernel` (gsplat/cuda/csrc/ProjectionEWA3DGSFused.cu) for the
pinhole camera, classic (non-antialiased) mode, in plain differentiable PyTorch:

- camera-space mean `R m + t`; a Gaussian is culled when z < near_plane or z > far_plane;
- covariance `R_q S S R_q^T` from the (normalised) quaternion, rotated to camera space;
- perspective Jacobian with gsplat's clamp of x/z, y/z to 1.3x the field of view (the clamp only
  changes the Jacobian, not the projected mean);
- 2D covariance dilated by eps2d on the diagonal; culled when its determinant is <= 0;
- opacity-aware 3-sigma extent: extend = min(3.33, sqrt(2 ln(opacity / (1/255)))), culled when
  opacity < 1/255; radius = ceil(extend * sqrt(diag of the dilated covariance)), one per axis;
- culled when both radii <= radius_clip, or when the radius box lies outside the image.

Culled entries get radii (0, 0) and zeros in means2d/conics/depths (gsplat leaves them unwritten); they get
no gradient. Radii are int32 [C, N, 2], exactly gsplat 1.5.3's non-packed output.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0  # gsplat's ALPHA_THRESHOLD (Common.h)
MAX_EXTEND = 3.33  # gsplat's sigma extent of the radius box


@dataclass(frozen=True)
class Projected:
    """What rasterization needs per (camera, Gaussian); invalid entries have radii == 0."""

    means2d: Tensor  # [C, N, 2] pixel coordinates (pixel centres at +0.5)
    conics: Tensor  # [C, N, 3] inverse dilated 2D covariance (a, b, c) = [[a, b], [b, c]]
    depths: Tensor  # [C, N] camera-space z
    radii: Tensor  # [C, N, 2] int32, 0 = culled

    @property
    def valid(self) -> Tensor:
        """[C, N] bool: the Gaussian takes part in this camera's image."""
        return (self.radii > 0).all(dim=-1)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices from wxyz quaternions of any norm. [N, 4] -> [N, 3, 3]."""
    q = quats / quats.norm(dim=-1, keepdim=True)  # [N, 4]
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))  # [N, 3, 3]


def covariances(quats: Tensor, scales: Tensor) -> Tensor:
    """World-space 3D covariances R S S R^T. quats [N, 4], scales [N, 3] -> [N, 3, 3]."""
    m = quat_to_rotmat(quats) * scales[:, None, :]  # [N, 3, 3] = R @ diag(s)
    return m @ m.transpose(-1, -2)


def project_gaussians(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    *,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
) -> Projected:
    """Project every Gaussian into every camera (see the module docstring for the exact rules)."""
    rot = viewmats[:, :3, :3]  # [C, 3, 3]
    trans = viewmats[:, :3, 3]  # [C, 3]
    mean_c = torch.einsum("cij,nj->cni", rot, means) + trans[:, None, :]  # [C, N, 3]
    cov_c = torch.einsum("cij,njk,clk->cnil", rot, covariances(quats, scales), rot)  # [C, N, 3, 3]

    x, y, z = mean_c.unbind(-1)  # [C, N] each
    valid = (z >= near_plane) & (z <= far_plane)  # [C, N]
    z = torch.where(valid, z, torch.ones_like(z))  # keeps culled entries finite (and their grads 0)

    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]  # [C, 1]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy  # [C, 1]
    lim_x_pos, lim_x_neg = (width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx  # [C, 1]
    lim_y_pos, lim_y_neg = (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy  # [C, 1]
    rz = 1.0 / z  # [C, N]
    tx = z * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))  # [C, N]
    ty = z * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))  # [C, N]
    zero = torch.zeros_like(z)
    jac = torch.stack(
        [fx * rz, zero, -fx * tx * rz * rz, zero, fy * rz, -fy * ty * rz * rz], dim=-1
    ).reshape(z.shape + (2, 3))  # [C, N, 2, 3]
    cov2d = jac @ cov_c @ jac.transpose(-1, -2)  # [C, N, 2, 2]
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # [C, N, 2]

    a = cov2d[..., 0, 0] + eps2d  # [C, N]
    b = cov2d[..., 0, 1]  # [C, N]
    c = cov2d[..., 1, 1] + eps2d  # [C, N]
    det = a * c - b * b  # [C, N]
    valid = valid & (det > 0)
    det = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det, -b / det, a / det], dim=-1)  # [C, N, 3]

    with torch.no_grad():
        opac = opacities.detach()[None, :].expand_as(z)  # [C, N]
        valid = valid & (opac >= ALPHA_THRESHOLD)
        ratio = torch.clamp_min(opac / ALPHA_THRESHOLD, 1.0)
        extend = torch.clamp_max(torch.sqrt(2.0 * torch.log(ratio)), MAX_EXTEND)  # [C, N]
        rx = torch.ceil(extend * torch.sqrt(torch.clamp_min(a.detach(), 0.0)))  # [C, N]
        ry = torch.ceil(extend * torch.sqrt(torch.clamp_min(c.detach(), 0.0)))  # [C, N]
        valid = valid & ~((rx <= radius_clip) & (ry <= radius_clip))
        mx, my = means2d.detach().unbind(-1)
        outside = (mx + rx <= 0) | (mx - rx >= width) | (my + ry <= 0) | (my - ry >= height)
        valid = valid & ~outside
        radii = torch.where(valid[..., None], torch.stack([rx, ry], dim=-1), 0.0).to(torch.int32)  # [C, N, 2]

    keep = valid[..., None]
    return Projected(
        means2d=torch.where(keep, means2d, torch.zeros_like(means2d)),
        conics=torch.where(keep, conics, torch.zeros_like(conics)),
        depths=torch.where(valid, mean_c[..., 2], torch.zeros_like(z)),
        radii=radii,
    )
