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

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from pipeline.render.projection import ALPHA_THRESHOLD, Projected, project_gaussians
from pipeline.render.tiles import DEFAULT_ELEMENT_BUDGET, DEFAULT_TILE_SIZE, TilePlan, build_tile_plan

MAX_ALPHA = 0.999  # gsplat clamps alpha to 0.999f
T_EPS = 1e-4  # gsplat stops a pixel when the transmittance would drop to <= 1e-4


def _tile_pixels(plan: TilePlan, tiles: Tensor, dtype: torch.dtype) -> Tensor:
    """Pixel centres of global tile ids [B] -> [B, P, 2] (x, y), P = tile_size^2, row-major in the tile."""
    ts = plan.tile_size
    local = tiles % plan.n_tiles
    ty = torch.div(local, plan.tile_width, rounding_mode="floor")
    tx = local % plan.tile_width
    ar = torch.arange(ts, device=tiles.device)
    py = (ty[:, None] * ts + ar[None, :]).to(dtype) + 0.5  # [B, ts]
    px = (tx[:, None] * ts + ar[None, :]).to(dtype) + 0.5  # [B, ts]
    grid_y = py[:, :, None].expand(-1, ts, ts)
    grid_x = px[:, None, :].expand(-1, ts, ts)
    return torch.stack([grid_x, grid_y], dim=-1).reshape(tiles.shape[0], ts * ts, 2)  # [B, P, 2]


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


def _alphas(m2: Tensor, con: Tensor, op: Tensor, pix: Tensor) -> dict[str, Tensor]:
    """Per (tile pixel, listed Gaussian) alphas and transmittances for one batch. All [B, P, K]."""
    dx = m2[:, None, :, 0] - pix[:, :, None, 0]  # [B, P, K]
    dy = m2[:, None, :, 1] - pix[:, :, None, 1]  # [B, P, K]
    ca, cb, cc = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]  # [B, 1, K]
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy  # [B, P, K]
    vis = torch.exp(-sigma)
    a_raw = op[:, None, :] * vis  # [B, P, K]
    alpha = torch.clamp_max(a_raw, MAX_ALPHA)
    use = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    alpha = torch.where(use, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1.0 - alpha, dim=-1)  # [B, P, K] transmittance after each Gaussian
    keep = t_incl > T_EPS  # early stop: exclusive of the Gaussian that would cross the threshold
    use = use & keep
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)  # [B, P, K]
    t_final = torch.where(keep, t_incl, torch.ones_like(t_incl)).amin(dim=-1)  # [B, P]
    return {
        "dx": dx, "dy": dy, "vis": vis, "a_raw": a_raw, "alpha": alpha, "use": use,
        "t_excl": t_excl, "t_final": t_final, "w": alpha * t_excl,
    }  # fmt: skip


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
            pix = _tile_pixels(plan, batch.tiles, means2d.dtype)  # [B, P, 2]
            r = _alphas(m2[g], con[g], op[g], pix)
            cam = torch.div(batch.tiles, plan.n_tiles, rounding_mode="floor")  # [B]
            out[batch.tiles] = torch.bmm(r["w"], col[g]) + r["t_final"][..., None] * bg[cam][:, None, :]
            t_fin[batch.tiles] = r["t_final"]
        render = _from_tiles(out, plan, height, width)  # [C, H, W, D]
        alphas = _from_tiles(1.0 - t_fin[..., None], plan, height, width)  # [C, H, W, 1]
        ctx.save_for_backward(means2d, conics, opacities, colors, backgrounds, alphas)
        ctx.plan, ctx.absgrad = plan, absgrad
        ctx.absgrad_target = means2d if absgrad else None
        return render, alphas

    @staticmethod
    @once_differentiable
    def backward(ctx, v_render, v_alphas):
        means2d, conics, opacities, colors, backgrounds, alphas = ctx.saved_tensors
        plan: TilePlan = ctx.plan
        C, N, D = colors.shape
        m2, con = _flat_with_pad(means2d), _flat_with_pad(conics)
        op, col = _flat_with_pad(opacities), _flat_with_pad(colors)
        bg = backgrounds if backgrounds is not None else colors.new_zeros(C, D)  # [C, D]
        vr = _to_tiles(v_render, plan)  # [CT, P, D]
        va = _to_tiles(v_alphas, plan)[..., 0]  # [CT, P]
        g_m2, g_con = torch.zeros_like(m2), torch.zeros_like(con)
        g_op, g_col = torch.zeros_like(op), torch.zeros_like(col)
        g_abs = torch.zeros_like(m2) if ctx.absgrad else None
        for batch in plan.batches:
            g = batch.gauss  # [B, K]
            gm, gcn, gop, gcol = m2[g], con[g], op[g], col[g]
            pix = _tile_pixels(plan, batch.tiles, means2d.dtype)
            r = _alphas(gm, gcn, gop, pix)
            cam = torch.div(batch.tiles, plan.n_tiles, rounding_mode="floor")
            v_out, v_a_out = vr[batch.tiles], va[batch.tiles]  # [B, P, D], [B, P]
            w, alpha, t_final = r["w"], r["alpha"], r["t_final"]
            # colours: d out / d c_k = w_k
            g_col.index_add_(0, g.reshape(-1), torch.bmm(w.transpose(1, 2), v_out).reshape(-1, D))
            # alphas: d out/d alpha_k = T_k c_k - (sum_{j>k} w_j c_j + T_final bg) / (1 - alpha_k)
            gc = torch.bmm(v_out, gcol.transpose(1, 2))  # [B, P, K]  v_out . c_k
            wgc = w * gc
            behind = torch.flip(torch.cumsum(torch.flip(wgc, [-1]), -1), [-1]) - wgc  # [B, P, K]
            g_bg = (v_out * bg[cam][:, None, :]).sum(-1)  # [B, P]
            ra = 1.0 / (1.0 - alpha)
            v_alpha = r["t_excl"] * gc - (behind + (t_final * (g_bg - v_a_out))[..., None]) * ra
            live = r["use"] & (r["a_raw"] <= MAX_ALPHA)  # the 0.999 clamp has no gradient
            v_alpha = torch.where(live, v_alpha, torch.zeros_like(v_alpha))
            v_sigma = -r["a_raw"] * v_alpha  # [B, P, K]
            dx, dy = r["dx"], r["dy"]
            ca, cb, cc = gcn[:, None, :, 0], gcn[:, None, :, 1], gcn[:, None, :, 2]
            vx = v_sigma * (ca * dx + cb * dy)  # [B, P, K]
            vy = v_sigma * (cb * dx + cc * dy)
            flat = g.reshape(-1)
            g_m2.index_add_(0, flat, torch.stack([vx.sum(1), vy.sum(1)], -1).reshape(-1, 2))
            vcon = torch.stack(
                [(0.5 * v_sigma * dx * dx).sum(1), (v_sigma * dx * dy).sum(1), (0.5 * v_sigma * dy * dy).sum(1)],
                dim=-1,
            )  # [B, K, 3]
            g_con.index_add_(0, flat, vcon.reshape(-1, 3))
            g_op.index_add_(0, flat, (r["vis"] * v_alpha).sum(1).reshape(-1))
            if g_abs is not None:
                g_abs.index_add_(0, flat, torch.stack([vx.abs().sum(1), vy.abs().sum(1)], -1).reshape(-1, 2))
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
