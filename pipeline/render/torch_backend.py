"""Pure-PyTorch tiled rasterizer with gsplat 1.5.3's semantics: runs anywhere, differentiable.

Forward per pixel (gsplat/cuda/csrc/RasterizeToPixels3DGSFwd.cu), Gaussians front to back:
    sigma = 0.5 (a dx^2 + c dy^2) + b dx dy,   dx = mean2d - pixel centre
    alpha = min(0.999, opacity * exp(-sigma)); skipped if sigma < 0 or alpha < 1/255
    next_T = T (1 - alpha); if next_T <= 1e-4 the pixel stops *before* adding this Gaussian
    colour += alpha T c;  T = next_T
    out = colour + T_final * background, alpha_out = 1 - T_final.
Vectorised per tile: T is a cumprod over the depth-sorted list, the early stop a mask on it.

Compositing is a custom autograd.Function with an analytic backward (the same derivatives as gsplat's
RasterizeToPixels3DGSBwd.cu), recomputed batch by batch from the saved inputs. So memory stays bounded
by the batch element budget in both passes, not by the number of pixel-Gaussian pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from pipeline.render.projection import ALPHA_THRESHOLD, Projected, project_gaussians
from pipeline.render.tiles import DEFAULT_ELEMENT_BUDGET, DEFAULT_TILE_SIZE, TilePlan, build_tile_plan

MAX_ALPHA = 0.999  # gsplat clamps alpha to 0.999f
T_EPS = 1e-4  # gsplat stops a pixel when the transmittance would drop to <= 1e-4


def _tile_axes(plan: TilePlan, tiles: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Pixel-centre x of the tile columns and y of the tile rows, each [B, ts], for global tile ids [B]."""
    ts = plan.tile_size
    local = tiles % plan.n_tiles
    ty = torch.div(local, plan.tile_width, rounding_mode="floor")
    tx = local % plan.tile_width
    ar = torch.arange(ts, device=tiles.device)
    px = (tx[:, None] * ts + ar[None, :]).to(dtype) + 0.5  # [B, ts]
    py = (ty[:, None] * ts + ar[None, :]).to(dtype) + 0.5  # [B, ts]
    return px, py


def _to_tiles(img: Tensor, plan: TilePlan) -> Tensor:
    """[C, H, W, D] -> [C * n_tiles, P, D], zero-padded to whole tiles."""
    C, H, W, D = img.shape
    ts, th, tw = plan.tile_size, plan.tile_height, plan.tile_width
    pad = img.new_zeros(C, th * ts, tw * ts, D)
    pad[:, :H, :W] = img
    return pad.reshape(C, th, ts, tw, ts, D).permute(0, 1, 3, 2, 4, 5).reshape(C * th * tw, ts * ts, D)


def _from_tiles(tiles: Tensor, plan: TilePlan, height: int, width: int) -> Tensor:
    """[C * n_tiles, P, D] -> [C, H, W, D]."""
    ts, th, tw = plan.tile_size, plan.tile_height, plan.tile_width
    C, D = plan.n_cameras, tiles.shape[-1]
    img = tiles.reshape(C, th, tw, ts, ts, D).permute(0, 1, 3, 2, 4, 5).reshape(C, th * ts, tw * ts, D)
    return img[:, :height, :width].contiguous()


@dataclass
class _Batch:
    """Per (tile pixel, listed Gaussian) quantities of one batch; full tensors are [B, P, K], P = ts * ts.

    The pixel grid of a tile is separable (x by column, y by row), so dx is [B, ts, K] per column and dy
    [B, ts, K] per row, and only sigma and what follows it are full size.
    """

    dx: Tensor  # [B, ts(col), K] mean2d.x - pixel x
    dy: Tensor  # [B, ts(row), K] mean2d.y - pixel y
    vis: Tensor  # [B, P, K] exp(-sigma)
    a_raw: Tensor  # [B, P, K] opacity * exp(-sigma), unclamped
    alpha: Tensor  # [B, P, K] alpha actually composited (0 where skipped or after the early stop)
    one_minus: Tensor  # [B, P, K] 1 - alpha before the early-stop mask (equal to it where composited)
    t_excl: Tensor  # [B, P, K] transmittance in front of each Gaussian
    t_final: Tensor  # [B, P] transmittance after the last composited Gaussian
    w: Tensor  # [B, P, K] blending weight alpha * T


def _below(value: float, dtype: torch.dtype) -> float:
    """The largest `dtype` number below `value`, so that `threshold(x, _below(v), ...)` keeps exactly x >= v."""
    v = torch.tensor(value, dtype=dtype)
    return torch.nextafter(v, torch.tensor(-torch.inf, dtype=dtype)).item()


def _alphas(m2: Tensor, con: Tensor, op: Tensor, px: Tensor, py: Tensor) -> _Batch:
    """m2 [B, K, 2], con [B, K, 3], op [B, K], px/py [B, ts] -> alphas and transmittances of the batch.

    Masks are applied with float ops (threshold, ceil) rather than boolean tensors: on CPU, where() and
    masked_fill() over bool masks run ~10x slower than an arithmetic op of the same size.
    """
    B, K = op.shape
    ts = px.shape[1]
    dt = op.dtype
    dx = m2[:, None, :, 0] - px[:, :, None]  # [B, ts(col), K]
    dy = m2[:, None, :, 1] - py[:, :, None]  # [B, ts(row), K]
    ca, cb, cc = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]  # [B, 1, K]
    # sigma = 0.5 a dx^2 + 0.5 c dy^2 + b dx dy, built [B, row, col, K] from the per-axis parts
    quad = (0.5 * ca * dx * dx)[:, None, :, :] + (0.5 * cc * dy * dy)[:, :, None, :]  # [B, ts, ts, K]
    sigma = quad.addcmul_((cb * dx)[:, None, :, :], dy[:, :, None, :]).reshape(B, ts * ts, K)  # [B, P, K]
    F.threshold(sigma, _below(0.0, dt), torch.inf, inplace=True)  # gsplat skips sigma < 0: alpha -> 0
    vis = sigma.neg_().exp_()  # [B, P, K] exp(-sigma), in place over sigma
    a_raw = vis * op[:, None, :]
    alpha = F.threshold(a_raw.clamp_max(MAX_ALPHA), _below(ALPHA_THRESHOLD, dt), 0.0, inplace=True)  # < 1/255
    one_minus = 1.0 - alpha  # [B, P, K]
    t_incl = torch.cumprod(one_minus, dim=-1)  # [B, P, K] transmittance after each Gaussian
    # early stop: a pixel ends before the Gaussian that would take T to <= 1e-4 (t_incl is non-increasing)
    alpha.mul_(F.threshold(t_incl, T_EPS, 0.0).ceil_())  # x (1 if T > 1e-4 else 0)
    t_final = F.threshold(t_incl, T_EPS, 1.0).amin(dim=-1)  # [B, P] T after the last composited one
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)  # [B, P, K]
    return _Batch(
        dx=dx, dy=dy, vis=vis, a_raw=a_raw, alpha=alpha, one_minus=one_minus,
        t_excl=t_excl, t_final=t_final, w=alpha * t_excl,
    )  # fmt: skip


def _flat_with_pad(x: Tensor) -> Tensor:
    """[C, N, ...] -> [C * N + 1, ...] with an all-zero pad row at the end (opacity 0: never drawn)."""
    flat = x.reshape((-1,) + x.shape[2:])
    return torch.cat([flat, flat.new_zeros((1,) + flat.shape[1:])], dim=0)


class _Composite(torch.autograd.Function):
    """Front-to-back alpha compositing of projected Gaussians over a tile plan."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, backgrounds, plan, width, height, absgrad):
        # means2d [C, N, 2], conics [C, N, 3], opacities [C, N], colors [C, N, D], backgrounds [C, D] | None
        C, N, D = colors.shape
        m2, con = _flat_with_pad(means2d), _flat_with_pad(conics)  # [CN+1, 2], [CN+1, 3]
        op, col = _flat_with_pad(opacities), _flat_with_pad(colors)  # [CN+1], [CN+1, D]
        bg = backgrounds if backgrounds is not None else colors.new_zeros(C, D)  # [C, D]
        P = plan.tile_size**2
        out = bg.repeat_interleave(plan.n_tiles, dim=0)[:, None, :].expand(-1, P, -1).clone()  # [CT, P, D]
        t_fin = colors.new_ones(C * plan.n_tiles, P)  # [CT, P]
        for batch in plan.batches:
            g = batch.gauss  # [B, K]
            px, py = _tile_axes(plan, batch.tiles, means2d.dtype)  # [B, ts] each
            r = _alphas(m2[g], con[g], op[g], px, py)
            cam = torch.div(batch.tiles, plan.n_tiles, rounding_mode="floor")  # [B]
            out[batch.tiles] = torch.baddbmm(r.t_final[..., None] * bg[cam][:, None, :], r.w, col[g])
            t_fin[batch.tiles] = r.t_final
        render = _from_tiles(out, plan, height, width)  # [C, H, W, D]
        alphas = _from_tiles(1.0 - t_fin[..., None], plan, height, width)  # [C, H, W, 1]
        ctx.save_for_backward(means2d, conics, opacities, colors, backgrounds, alphas)
        ctx.plan, ctx.absgrad = plan, absgrad
        ctx.absgrad_target = means2d if absgrad else None
        return render, alphas

    @staticmethod
    @once_differentiable
    def backward(ctx, v_render, v_alphas):
        """gsplat's RasterizeToPixels3DGSBwd derivatives, vectorised over (pixel, Gaussian) per batch."""
        means2d, conics, opacities, colors, backgrounds, alphas = ctx.saved_tensors
        plan: TilePlan = ctx.plan
        C, N, D = colors.shape
        ts = plan.tile_size
        m2, con = _flat_with_pad(means2d), _flat_with_pad(conics)
        op, col = _flat_with_pad(opacities), _flat_with_pad(colors)
        bg = backgrounds if backgrounds is not None else colors.new_zeros(C, D)  # [C, D]
        vr = _to_tiles(v_render.contiguous(), plan)  # [CT, P, D]
        va = _to_tiles(v_alphas.contiguous(), plan)[..., 0]  # [CT, P]
        g_m2, g_con = torch.zeros_like(m2), torch.zeros_like(con)
        g_op, g_col = torch.zeros_like(op), torch.zeros_like(col)
        g_abs = torch.zeros_like(m2) if ctx.absgrad else None
        for batch in plan.batches:
            g = batch.gauss  # [B, K]
            B, K = g.shape
            gm, gcn, gop, gcol = m2[g], con[g], op[g], col[g]
            px, py = _tile_axes(plan, batch.tiles, means2d.dtype)
            r = _alphas(gm, gcn, gop, px, py)
            cam = torch.div(batch.tiles, plan.n_tiles, rounding_mode="floor")
            v_out, v_a_out = vr[batch.tiles], va[batch.tiles]  # [B, P, D], [B, P]
            flat = g.reshape(-1)
            # colours: d out / d c_k = w_k
            g_col.index_add_(0, flat, torch.bmm(r.w.transpose(1, 2), v_out).reshape(-1, D))
            # alphas: d out / d alpha_k = T_k c_k - (sum_{j>k} w_j c_j + T_final bg) / (1 - alpha_k)
            gc = torch.bmm(v_out, gcol.transpose(1, 2))  # [B, P, K]  v_out . c_k
            wgc = r.w * gc
            behind = torch.flip(torch.flip(wgc, [-1]).cumsum_(-1), [-1]).sub_(wgc)  # [B, P, K] sum_{j>k}
            g_bg = (v_out * bg[cam][:, None, :]).sum(-1)  # [B, P]
            tail = (r.t_final * (g_bg - v_a_out))[..., None]  # [B, P, 1] background and alpha-output terms
            v_alpha = r.t_excl.mul_(gc).sub_(behind.add_(tail).div_(r.one_minus))  # [B, P, K] (reuses buffers)
            # only composited Gaussians off the 0.999 clamp get sigma/opacity gradients (as gsplat)
            live = r.alpha.ceil_()  # 1 where composited (alpha in [1/255, 0.999]), else 0
            if bool((gop > MAX_ALPHA).any()):  # only such opacities can reach the clamp
                live = live * (r.a_raw <= MAX_ALPHA)
            u = r.vis.mul_(v_alpha).mul_(live)  # [B, P, K] d L / d opacity; d L / d sigma = -opacity * u
            u4 = u.reshape(B, ts, ts, K)  # [B, row, col, K]
            s_col = u4.sum(1)  # [B, col, K]
            s_row = u4.sum(2)  # [B, row, K]
            g_op.index_add_(0, flat, s_col.sum(1).reshape(-1))
            dx, dy = r.dx, r.dy  # [B, col, K], [B, row, K]
            u_dx = (s_col * dx).sum(1)  # [B, K]  sum_p u dx
            u_dy = (s_row * dy).sum(1)
            u_dxx = (s_col * dx * dx).sum(1)
            u_dyy = (s_row * dy * dy).sum(1)
            u_dxy = ((u4 * dx[:, None, :, :]).sum(2) * dy).sum(1)
            neg_op = -gop  # [B, K]
            ca, cb, cc = gcn[..., 0], gcn[..., 1], gcn[..., 2]  # [B, K]
            v_m2 = torch.stack([ca * u_dx + cb * u_dy, cb * u_dx + cc * u_dy], -1) * neg_op[..., None]
            g_m2.index_add_(0, flat, v_m2.reshape(-1, 2))
            v_con = torch.stack([0.5 * u_dxx, u_dxy, 0.5 * u_dyy], -1) * neg_op[..., None]  # [B, K, 3]
            g_con.index_add_(0, flat, v_con.reshape(-1, 3))
            if g_abs is not None:  # sum over pixels of |per-pixel d L / d mean2d| (AbsGS), as gsplat
                ux = ca[:, None, None, :] * dx[:, None, :, :] + cb[:, None, None, :] * dy[:, :, None, :]
                uy = cb[:, None, None, :] * dx[:, None, :, :] + cc[:, None, None, :] * dy[:, :, None, :]
                au = u4.abs()
                v_abs = torch.stack([(au * ux.abs()).sum((1, 2)), (au * uy.abs()).sum((1, 2))], -1) * gop[..., None]
                g_abs.index_add_(0, flat, v_abs.reshape(-1, 2))
        if g_abs is not None:
            ctx.absgrad_target.absgrad = g_abs[:-1].reshape(C, N, 2)
        g_bg_out = None
        if backgrounds is not None and ctx.needs_input_grad[4]:
            g_bg_out = (v_render * (1.0 - alphas)).sum(dim=(1, 2))  # [C, D]
        return (
            g_m2[:-1].reshape(C, N, 2),
            g_con[:-1].reshape(C, N, 3),
            g_op[:-1].reshape(C, N),
            g_col[:-1].reshape(C, N, D),
            g_bg_out,
            None,
            None,
            None,
            None,
        )


def composite(
    proj: Projected,
    opacities: Tensor,  # [C, N]
    colors: Tensor,  # [C, N, D]
    backgrounds: Tensor | None,  # [C, D]
    width: int,
    height: int,
    *,
    absgrad: bool = False,
    tile_size: int = DEFAULT_TILE_SIZE,
    element_budget: int = DEFAULT_ELEMENT_BUDGET,
) -> tuple[Tensor, Tensor, TilePlan]:
    """Rasterize projected Gaussians -> (colours [C, H, W, D], alphas [C, H, W, 1], the tile plan)."""
    plan = build_tile_plan(proj.means2d, proj.radii, proj.depths, width, height, tile_size, element_budget)
    render, alphas = _Composite.apply(
        proj.means2d, proj.conics, opacities, colors, backgrounds, plan, width, height, absgrad
    )
    return render, alphas, plan


def rasterize_torch(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,  # [C, N, D] per-camera colours (SH already evaluated)
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    radius_clip: float,
    backgrounds: Tensor | None,
    absgrad: bool,
    proj: Projected | None = None,
    tile_size: int = DEFAULT_TILE_SIZE,
    element_budget: int = DEFAULT_ELEMENT_BUDGET,
) -> tuple[Tensor, Tensor, dict]:
    """Torch backend body: projection (unless given) + tiled compositing + gsplat-shaped info."""
    if proj is None:
        proj = project_gaussians(
            means, quats, scales, opacities, viewmats, Ks, width, height,
            eps2d=eps2d, near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
        )  # fmt: skip
    C, N = proj.depths.shape
    opac_c = opacities[None, :].expand(C, N)  # [C, N]
    render, alphas, plan = composite(
        proj, opac_c, colors, backgrounds, width, height,
        absgrad=absgrad, tile_size=tile_size, element_budget=element_budget,
    )  # fmt: skip
    info = {
        "batch_ids": None,
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": proj.radii,
        "means2d": proj.means2d,
        "depths": proj.depths,
        "conics": proj.conics,
        "opacities": opac_c,
        "tile_width": plan.tile_width,
        "tile_height": plan.tile_height,
        "tiles_per_gauss": plan.tiles_per_gauss,
        "flatten_ids": plan.flatten_ids.to(torch.int32),
        "isect_offsets": plan.isect_offsets.to(torch.int32),
        "width": width,
        "height": height,
        "tile_size": plan.tile_size,
        "n_batches": 1,
        "n_cameras": C,
    }
    return render, alphas, info
