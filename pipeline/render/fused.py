"""Fused two-opacity rasterizer (Triton): RGB with the appearance opacity and d LD channels with the semantic
opacity, composited in ONE pass over ONE depth-sorted tile list per view.

Why: stage 1's joint step rasterized twice with gsplat (a second projection, sort and 16-channel pass), about
1.5x a plain 3DGS step (BENCHMARKS.md, "Where the time goes"). Both passes share the projection, the per-pixel
Gaussian order and exp(-sigma); only the opacity, the transmittance and the channels differ.

Math per pixel, Gaussians front to back (gsplat 1.5.3's classic rules, written out in render/torch_backend.py):
    sigma = 0.5 (a dx^2 + c dy^2) + b dx dy, dx = mean2d - pixel centre; skipped where sigma < 0
    alpha = min(0.999, o exp(-sigma)), alpha_s = min(0.999, o_s exp(-sigma)); each skipped below 1/255
    two transmittances T, T_s, each stops its own channels *before* the Gaussian that would take it to <= 1e-4
    rgb = sum alpha_k T_k c_k + T bg,  ld = sum alpha_s,k T_s,k f_k (black background); alphas 1 - T, 1 - T_s.
Culling and footprints come from max(o, o_s) (the projection is opacity-aware), so neither channel set loses a
Gaussian; a pixel outside a Gaussian's own-opacity box has alpha < 1/255 there and is skipped, so each result
equals a separate rasterization with its own opacity.

Kernel layout: one program per (camera, 16x16 tile); the tile's list is walked in blocks of BK Gaussians. In a
block, alphas are a [P, BK] matrix, the transmittance in front of each Gaussian an inclusive cumprod along the
block times the carried T, and the early stop a mask (T only falls, so "T_next > 1e-4" is a prefix), so colours
accumulate as one [P, BK] x [BK, D] product. The backward walks the same blocks front to back, recomputing the
same masks (so the stop decisions are the forward's), and takes the weight behind each Gaussian as
(the pixel's total) - (the running prefix), the total read from the forward output.

CPU: Triton's interpreter (TRITON_INTERPRET=1) runs the same kernels on CPU tensors; it is set here when no
CUDA device exists, before the kernels are defined (triton.jit reads it at decoration time).
"""

from __future__ import annotations

import os
import sys

import torch

from pipeline import TRITON_SET_LATE  # noqa: E402

# triton imported before the switch was set (pipeline/__init__.py sets it first, unless triton came earlier):
# its helpers are compiled-mode functions that an interpreted kernel cannot call
_TRITON_TOO_EARLY = TRITON_SET_LATE or ("triton" in sys.modules and "TRITON_INTERPRET" not in os.environ)
if not torch.cuda.is_available() and "TRITON_INTERPRET" not in os.environ:
    os.environ["TRITON_INTERPRET"] = "1"  # no GPU: the interpreter is the only way to run the kernels

import triton  # noqa: E402
import triton.language as tl  # noqa: E402
from torch import Tensor  # noqa: E402
from torch.autograd.function import once_differentiable  # noqa: E402

from pipeline.core.errors import ParamError  # noqa: E402

INTERPRET = os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")
TILE_SIZE = 16
DEFAULT_BLOCK = 16  # Gaussians per block (tl.dot needs >= 16)
DEFAULT_WARPS = 4
# pixel rows of a 16-wide tile per program: P = 16 x ROWS pixels, so the [P, BK] temporaries fit the registers
# (ptxas -v, sm_90a, Triton 3.8: see BENCHMARKS.md); the programs of one tile share its list. The interpreter has
# no registers but a cost per program, so it takes whole tiles (the tests cover other ROWS explicitly).
DEFAULT_ROWS = 16 if INTERPRET else 4


def _pad(n: int) -> int:
    """Channel count padded to a power of two >= 16 (tl.dot's smallest operand side)."""
    return max(16, triton.next_power_of_2(max(int(n), 1)))


@triton.jit
def _block_alphas(ids_ptr, m2_ptr, con_ptr, op_ptr, sop_ptr, b, end, N, px, py, BK: tl.constexpr):
    """One block of a tile's list -> ids, in-range mask, the conic terms, dx, dy, exp(-sigma), both alphas."""
    k = b + tl.arange(0, BK)
    km = k < end
    gid = tl.load(ids_ptr + k, mask=km, other=0)  # [BK] flat camera * N + gaussian
    g = gid % N
    mx = tl.load(m2_ptr + gid * 2, mask=km, other=0.0)
    my = tl.load(m2_ptr + gid * 2 + 1, mask=km, other=0.0)
    ca = tl.load(con_ptr + gid * 3, mask=km, other=0.0)
    cb = tl.load(con_ptr + gid * 3 + 1, mask=km, other=0.0)
    cc = tl.load(con_ptr + gid * 3 + 2, mask=km, other=0.0)
    o = tl.load(op_ptr + g, mask=km, other=0.0)
    so = tl.load(sop_ptr + g, mask=km, other=0.0)
    dx = mx[None, :] - px[:, None]  # [P, BK]
    dy = my[None, :] - py[:, None]
    sig = 0.5 * (ca[None, :] * dx * dx + cc[None, :] * dy * dy) + cb[None, :] * dx * dy
    vis = tl.exp(-sig)
    ok = (sig >= 0.0) & km[None, :]
    a_raw = o[None, :] * vis
    sa_raw = so[None, :] * vis
    a = tl.minimum(a_raw, 0.999)
    a = tl.where(ok & (a >= 1.0 / 255.0), a, 0.0)
    sa = tl.minimum(sa_raw, 0.999)
    sa = tl.where(ok & (sa >= 1.0 / 255.0), sa, 0.0)
    return gid, g, km, ca, cb, cc, o, so, dx, dy, vis, a_raw, sa_raw, a, sa


@triton.jit
def _transmit(a, T, done):
    """Front-to-back compositing of one block for one opacity -> weights, T in front, 1 - a, new T, new done."""
    om = 1.0 - a
    nT = T[:, None] * tl.cumprod(om, axis=1)  # [P, BK] transmittance after each Gaussian
    draw = (nT > 1e-4) & (done == 0)[:, None]
    t_ex = nT / om  # transmittance in front (om >= 0.001)
    w = tl.where(draw, a * t_ex, 0.0)
    T_new = tl.min(tl.where(draw, nT, T[:, None]), axis=1)
    done_new = done | (tl.min(nT, axis=1) <= 1e-4)
    return w, draw, t_ex, om, T_new, done_new


@triton.jit
def _program_pixels(off_ptr, W, H, TW, NT, TS: tl.constexpr, ROWS: tl.constexpr):
    """This program's pixels (forward and backward walk the same ones): a band of ROWS rows of one TS x TS tile,
    as camera, column/row [P], inside the image [P], pixel centres [P], and its tile list [start, end)."""
    pid = tl.program_id(0)
    NSUB: tl.constexpr = TS // ROWS
    tid = pid // NSUB  # camera * n_tiles + tile: the tile list this program walks
    sub = pid % NSUB  # which band of ROWS pixel rows of the tile
    cam = tid // NT
    tile = tid % NT
    P: tl.constexpr = TS * ROWS
    p = tl.arange(0, P)
    ix = (tile % TW) * TS + p % TS
    iy = (tile // TW) * TS + sub * ROWS + p // TS
    inside = (ix < W) & (iy < H)
    px = ix.to(tl.float32) + 0.5
    py = iy.to(tl.float32) + 0.5
    start = tl.load(off_ptr + tid)
    end = tl.load(off_ptr + tid + 1)
    return cam, ix, iy, inside, px, py, start, end


@triton.jit
def _fwd_kernel(ids_ptr, off_ptr, m2_ptr, con_ptr, op_ptr, sop_ptr, col_ptr, feat_ptr, bg_ptr,
                out_ptr, tf_ptr, sout_ptr, stf_ptr,
                N, W, H, TW, NT,
                D: tl.constexpr, F: tl.constexpr, DP: tl.constexpr, FP: tl.constexpr, HAS_SEM: tl.constexpr,
                TS: tl.constexpr, ROWS: tl.constexpr, BK: tl.constexpr, PREC: tl.constexpr):
    P: tl.constexpr = TS * ROWS
    cam, ix, iy, inside, px, py, start, end = _program_pixels(off_ptr, W, H, TW, NT, TS, ROWS)
    dch = tl.arange(0, DP)
    fch = tl.arange(0, FP)
    T = tl.full([P], 1.0, tl.float32)
    Ts = tl.full([P], 1.0, tl.float32)
    done = inside == 0
    if HAS_SEM:
        done_s = inside == 0
    else:
        done_s = inside | (inside == 0)  # no LD channels: never holds the tile open
    acc = tl.zeros([P, DP], tl.float32)
    acc_s = tl.zeros([P, FP], tl.float32)
    b = start
    live = tl.sum((done == 0).to(tl.int32) + (done_s == 0).to(tl.int32), axis=0)
    while (b < end) & (live > 0):
        gid, g, km, ca, cb, cc, o, so, dx, dy, vis, a_raw, sa_raw, a, sa = _block_alphas(
            ids_ptr, m2_ptr, con_ptr, op_ptr, sop_ptr, b, end, N, px, py, BK)
        w, draw, t_ex, om, T, done = _transmit(a, T, done)
        col = tl.load(col_ptr + gid[:, None] * D + dch[None, :], mask=km[:, None] & (dch < D)[None, :], other=0.0)
        acc += tl.dot(w, col, input_precision=PREC)  # [P, BK] x [BK, DP]
        if HAS_SEM:
            ws, draws, ts_ex, oms, Ts, done_s = _transmit(sa, Ts, done_s)
            feat = tl.load(feat_ptr + g[:, None] * F + fch[None, :], mask=km[:, None] & (fch < F)[None, :],
                           other=0.0)
            acc_s += tl.dot(ws, feat, input_precision=PREC)
        live = tl.sum((done == 0).to(tl.int32) + (done_s == 0).to(tl.int32), axis=0)
        b += BK
    pix = (cam * H + iy) * W + ix  # [P] flat pixel id
    bg = tl.load(bg_ptr + cam * D + dch, mask=dch < D, other=0.0)
    tl.store(out_ptr + pix[:, None] * D + dch[None, :], acc + T[:, None] * bg[None, :],
             mask=inside[:, None] & (dch < D)[None, :])
    tl.store(tf_ptr + pix, T, mask=inside)
    if HAS_SEM:
        tl.store(sout_ptr + pix[:, None] * F + fch[None, :], acc_s, mask=inside[:, None] & (fch < F)[None, :])
        tl.store(stf_ptr + pix, Ts, mask=inside)


@triton.jit
def _alpha_grad(w, g, a, t_ex, om, draw, a_raw, vis, total, tail, S):
    """dL/d(opacity) per (pixel, Gaussian) for one opacity, and the new running prefix of sum_k w_k g_k.

    dL/dalpha_k = T_k g_k - (sum_{j>k} w_j g_j + tail) / (1 - alpha_k), g_k = v_out . c_k,
    tail = T_final (v_out . bg - v_alpha_out); sum_{j>k} = total - prefix up to k (inclusive).
    """
    wg = w * g
    after = total[:, None] - (S[:, None] + tl.cumsum(wg, axis=1))
    v_a = t_ex * g - (after + tail[:, None]) / om
    live = draw & (a > 0.0) & (a_raw <= 0.999)  # composited (alpha >= 1/255, in front of the stop), off the clamp
    u = tl.where(live, v_a * vis, 0.0)  # dL/d opacity; dL/d sigma = -opacity * u
    return u, S + tl.sum(wg, axis=1)


@triton.jit
def _bwd_kernel(ids_ptr, off_ptr, m2_ptr, con_ptr, op_ptr, sop_ptr, col_ptr, feat_ptr, bg_ptr,
                out_ptr, tf_ptr, sout_ptr, stf_ptr, vout_ptr, valpha_ptr, vsout_ptr, vsalpha_ptr,
                g_m2_ptr, g_con_ptr, g_op_ptr, g_sop_ptr, g_col_ptr, g_feat_ptr,
                N, W, H, TW, NT,
                D: tl.constexpr, F: tl.constexpr, DP: tl.constexpr, FP: tl.constexpr, HAS_SEM: tl.constexpr,
                TS: tl.constexpr, ROWS: tl.constexpr, BK: tl.constexpr, PREC: tl.constexpr):
    P: tl.constexpr = TS * ROWS
    cam, ix, iy, inside, px, py, start, end = _program_pixels(off_ptr, W, H, TW, NT, TS, ROWS)
    dch = tl.arange(0, DP)
    fch = tl.arange(0, FP)
    pix = (cam * H + iy) * W + ix
    dm = inside[:, None] & (dch < D)[None, :]
    vo = tl.load(vout_ptr + pix[:, None] * D + dch[None, :], mask=dm, other=0.0)  # [P, DP]
    out = tl.load(out_ptr + pix[:, None] * D + dch[None, :], mask=dm, other=0.0)
    bg = tl.load(bg_ptr + cam * D + dch, mask=dch < D, other=0.0)
    T_f = tl.load(tf_ptr + pix, mask=inside, other=1.0)
    v_bg = tl.sum(vo * bg[None, :], axis=1)  # [P]
    total = tl.sum(vo * out, axis=1) - T_f * v_bg  # sum_k w_k g_k
    tail = T_f * (v_bg - tl.load(valpha_ptr + pix, mask=inside, other=0.0))
    S = tl.zeros([P], tl.float32)
    T = tl.full([P], 1.0, tl.float32)
    done = inside == 0
    if HAS_SEM:
        fm = inside[:, None] & (fch < F)[None, :]
        vs = tl.load(vsout_ptr + pix[:, None] * F + fch[None, :], mask=fm, other=0.0)  # [P, FP]
        Ts_f = tl.load(stf_ptr + pix, mask=inside, other=1.0)
        total_s = tl.sum(vs * tl.load(sout_ptr + pix[:, None] * F + fch[None, :], mask=fm, other=0.0), axis=1)
        tail_s = -Ts_f * tl.load(vsalpha_ptr + pix, mask=inside, other=0.0)
        done_s = inside == 0
    else:
        vs = tl.zeros([P, FP], tl.float32)
        total_s = tl.zeros([P], tl.float32)
        tail_s = tl.zeros([P], tl.float32)
        done_s = inside | (inside == 0)
    S_s = tl.zeros([P], tl.float32)
    Ts = tl.full([P], 1.0, tl.float32)
    b = start
    live = tl.sum((done == 0).to(tl.int32) + (done_s == 0).to(tl.int32), axis=0)
    while (b < end) & (live > 0):
        gid, g, km, ca, cb, cc, o, so, dx, dy, vis, a_raw, sa_raw, a, sa = _block_alphas(
            ids_ptr, m2_ptr, con_ptr, op_ptr, sop_ptr, b, end, N, px, py, BK)
        w, draw, t_ex, om, T, done = _transmit(a, T, done)
        col = tl.load(col_ptr + gid[:, None] * D + dch[None, :], mask=km[:, None] & (dch < D)[None, :], other=0.0)
        gk = tl.dot(vo, tl.trans(col), input_precision=PREC)  # [P, BK] v_out . c_k
        u, S = _alpha_grad(w, gk, a, t_ex, om, draw, a_raw, vis, total, tail, S)
        v_sig = -o[None, :] * u  # [P, BK]
        tl.atomic_add(g_op_ptr + g, tl.sum(u, axis=0), mask=km)
        v_col = tl.dot(tl.trans(w), vo, input_precision=PREC)  # [BK, DP]
        tl.atomic_add(g_col_ptr + gid[:, None] * D + dch[None, :], v_col, mask=km[:, None] & (dch < D)[None, :])
        if HAS_SEM:
            ws, draws, ts_ex, oms, Ts, done_s = _transmit(sa, Ts, done_s)
            feat = tl.load(feat_ptr + g[:, None] * F + fch[None, :], mask=km[:, None] & (fch < F)[None, :],
                           other=0.0)
            gs = tl.dot(vs, tl.trans(feat), input_precision=PREC)  # [P, BK]
            us, S_s = _alpha_grad(ws, gs, sa, ts_ex, oms, draws, sa_raw, vis, total_s, tail_s, S_s)
            v_sig += -so[None, :] * us
            tl.atomic_add(g_sop_ptr + g, tl.sum(us, axis=0), mask=km)
            v_feat = tl.dot(tl.trans(ws), vs, input_precision=PREC)  # [BK, FP]
            tl.atomic_add(g_feat_ptr + g[:, None] * F + fch[None, :], v_feat,
                          mask=km[:, None] & (fch < F)[None, :])
        # sigma = 0.5 a dx^2 + b dx dy + 0.5 c dy^2, dx = mean.x - pixel.x
        s_dx = tl.sum(v_sig * dx, axis=0)  # [BK]
        s_dy = tl.sum(v_sig * dy, axis=0)
        tl.atomic_add(g_m2_ptr + gid * 2, ca * s_dx + cb * s_dy, mask=km)
        tl.atomic_add(g_m2_ptr + gid * 2 + 1, cb * s_dx + cc * s_dy, mask=km)
        tl.atomic_add(g_con_ptr + gid * 3, 0.5 * tl.sum(v_sig * dx * dx, axis=0), mask=km)
        tl.atomic_add(g_con_ptr + gid * 3 + 1, tl.sum(v_sig * dx * dy, axis=0), mask=km)
        tl.atomic_add(g_con_ptr + gid * 3 + 2, 0.5 * tl.sum(v_sig * dy * dy, axis=0), mask=km)
        live = tl.sum((done == 0).to(tl.int32) + (done_s == 0).to(tl.int32), axis=0)
        b += BK


def _check_device(t: Tensor) -> None:
    if t.is_cuda and INTERPRET:
        raise ParamError("render backend 'fused': TRITON_INTERPRET=1 is set, which runs kernels on CPU tensors only")
    if not t.is_cuda and not INTERPRET:
        raise ParamError("render backend 'fused' on CPU tensors needs TRITON_INTERPRET=1 set before import")
    if not t.is_cuda and _TRITON_TOO_EARLY:
        raise ParamError("render backend 'fused' on CPU: triton was imported before TRITON_INTERPRET was set "
                         "(import pipeline first, or set TRITON_INTERPRET=1 in the environment)")


class FusedComposite(torch.autograd.Function):
    """(means2d, conics, o, o_s, colours, LD codes) + one tile list -> (rgb, alpha, ld, alpha_s), analytic backward."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, sem_opacities, colors, feats, backgrounds, ids, offsets,
                width, height, tile_width, block, warps, precision, rows):
        # means2d [C, N, 2], conics [C, N, 3], opacities/sem_opacities [N], colors [C, N, D], feats [N, F] or None,
        # backgrounds [C, D] or None, ids [M] int32 flat (camera * N + gaussian), offsets [C * n_tiles + 1] int32
        _check_device(means2d)
        C, N, D = colors.shape
        has_sem = feats is not None
        F = feats.shape[1] if has_sem else 1
        dev = means2d.device
        n_tiles = offsets.numel() - 1
        m2, con = means2d.detach().contiguous(), conics.detach().contiguous()
        op = opacities.detach().contiguous()
        sop = sem_opacities.detach().contiguous() if has_sem else op
        col = colors.detach().contiguous()
        ft = feats.detach().contiguous() if has_sem else col.new_zeros(1, 1)
        bg = backgrounds.detach().contiguous() if backgrounds is not None else col.new_zeros(C, D)
        ids_k = ids if ids.numel() > 0 else ids.new_zeros(1)
        out = col.new_empty(C, height, width, D)  # [C, H, W, D]
        tf = col.new_empty(C, height, width)  # [C, H, W] final T
        sout = col.new_empty(C, height, width, F) if has_sem else col.new_zeros(1)
        stf = col.new_empty(C, height, width) if has_sem else col.new_zeros(1)
        meta = dict(D=D, F=F, DP=_pad(D), FP=_pad(F), HAS_SEM=has_sem, TS=TILE_SIZE, ROWS=rows, BK=block,
                    PREC=precision)
        launch = {} if INTERPRET else {"num_warps": warps}
        if n_tiles > 0 and N > 0:
            _fwd_kernel[(n_tiles * (TILE_SIZE // rows),)](ids_k, offsets, m2, con, op, sop, col, ft, bg, out, tf, sout, stf,
                                    N, width, height, tile_width, n_tiles // C, **meta, **launch)
        else:
            out.copy_(bg[:, None, None, :].expand_as(out))
            tf.fill_(1.0)
            if has_sem:
                sout.zero_()
                stf.fill_(1.0)
        ctx.save_for_backward(m2, con, op, sop, col, ft, bg, ids_k, offsets, out, tf, sout, stf)
        ctx.cfg = (C, N, D, F, has_sem, width, height, tile_width, meta, launch, backgrounds is not None)
        alphas = (1.0 - tf)[..., None]  # [C, H, W, 1]
        if not has_sem:
            return out, alphas, None, None
        return out, alphas, sout, (1.0 - stf)[..., None]

    @staticmethod
    @once_differentiable
    def backward(ctx, v_out, v_alpha, v_sout, v_salpha):
        m2, con, op, sop, col, ft, bg, ids, offsets, out, tf, sout, stf = ctx.saved_tensors
        C, N, D, F, has_sem, width, height, tile_width, meta, launch, has_bg = ctx.cfg
        n_tiles = offsets.numel() - 1
        zeros_img = col.new_zeros(C, height, width)
        v_out = v_out.contiguous() if v_out is not None else torch.zeros_like(out)
        v_alpha = v_alpha[..., 0].contiguous() if v_alpha is not None else zeros_img
        if has_sem:
            v_sout = v_sout.contiguous() if v_sout is not None else torch.zeros_like(sout)
            v_salpha = v_salpha[..., 0].contiguous() if v_salpha is not None else zeros_img
        else:
            v_sout, v_salpha = col.new_zeros(1), col.new_zeros(1)
        g_m2, g_con = torch.zeros_like(m2), torch.zeros_like(con)
        g_op, g_sop = torch.zeros_like(op), torch.zeros_like(op)
        g_col, g_ft = torch.zeros_like(col), torch.zeros_like(ft)
        if n_tiles > 0 and N > 0:
            _bwd_kernel[(n_tiles * (TILE_SIZE // meta["ROWS"]),)](ids, offsets, m2, con, op, sop, col, ft, bg, out, tf, sout, stf,
                                    v_out, v_alpha, v_sout, v_salpha, g_m2, g_con, g_op, g_sop, g_col, g_ft,
                                    N, width, height, tile_width, n_tiles // C, **meta, **launch)
        g_bg = (v_out * tf[..., None]).sum(dim=(1, 2)) if has_bg else None  # [C, D]
        return (g_m2, g_con, g_op, g_sop if has_sem else None, g_col, g_ft if has_sem else None, g_bg,
                None, None, None, None, None, None, None, None, None)


@torch.no_grad()
def tile_lists(means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int,
               use_gsplat: bool) -> tuple[Tensor, Tensor, int, Tensor]:
    """One depth-sorted tile list per view -> (flat ids int32 [M], offsets int32 [C * n_tiles + 1], tile width,
    tiles_per_gauss [C, N]). gsplat's isect_tiles on CUDA (use_gsplat), else our build_tile_plan (same rules)."""
    C = means2d.shape[0]
    tw = (width + TILE_SIZE - 1) // TILE_SIZE
    th = (height + TILE_SIZE - 1) // TILE_SIZE
    if use_gsplat:
        from gsplat import isect_offset_encode, isect_tiles

        tpg, isect_ids, flat = isect_tiles(means2d, radii, depths, TILE_SIZE, tw, th, packed=False, n_images=C)
        offs = isect_offset_encode(isect_ids, C, tw, th).reshape(-1)  # [C * n_tiles]
    else:
        from pipeline.render.tiles import build_tile_plan

        plan = build_tile_plan(means2d, radii, depths, width, height, TILE_SIZE, make_batches=False)
        flat, offs, tpg = plan.flatten_ids, plan.isect_offsets.reshape(-1), plan.tiles_per_gauss
    end = torch.tensor([flat.numel()], dtype=torch.int32, device=means2d.device)
    return flat.to(torch.int32).contiguous(), torch.cat([offs.to(torch.int32), end]), tw, tpg


def rasterize_fused(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N] appearance
    colors: Tensor,  # [N, D], or SH [N, K, 3]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    *,
    sem_opacities: Tensor | None,  # [N]
    sem_colors: Tensor | None,  # [N, F] LD codes (black background)
    sh_degree: int | None,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    radius_clip: float,
    backgrounds: Tensor | None,  # [C, D]
    block: int = DEFAULT_BLOCK,
    warps: int = DEFAULT_WARPS,
    precision: str = "ieee",
    rows: int = DEFAULT_ROWS,
) -> tuple[Tensor, Tensor, dict]:
    """One projection (culled and bounded by max(o, o_s)), one tile sort, one fused pass -> gsplat-shaped info,
    plus info["sem_render"] [C, H, W, F] and info["sem_alphas"] [C, H, W, 1] when LD codes are given."""
    from pipeline.render.inputs import per_camera_colors
    from pipeline.render.projection import project_gaussians

    if means.dtype != torch.float32:
        raise ValueError(f"render backend 'fused' supports float32 only, got {means.dtype}")
    has_sem = sem_colors is not None
    cull_op = torch.maximum(opacities, sem_opacities).detach() if has_sem else opacities.detach()  # [N]
    use_gsplat = means.is_cuda and not INTERPRET
    if use_gsplat:
        from gsplat import fully_fused_projection  # lazy: CUDA only

        radii, means2d, depths, conics, _ = fully_fused_projection(
            means, None, quats, scales, viewmats, Ks, int(width), int(height), eps2d=eps2d,
            near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip, packed=False, opacities=cull_op,
        )  # fmt: skip
    else:
        proj = project_gaussians(means, quats, scales, cull_op, viewmats, Ks, width, height, eps2d=eps2d,
                                 near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip)
        radii, means2d, depths, conics = proj.radii, proj.means2d, proj.depths, proj.conics
    valid = (radii > 0).all(-1)  # [C, N]
    if use_gsplat and sh_degree is not None:
        from gsplat import spherical_harmonics

        campos = torch.inverse(viewmats)[:, :3, 3]  # [C, 3]
        dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
        shs = torch.broadcast_to(colors[None], (dirs.shape[0],) + tuple(colors.shape))  # [C, N, K, 3]
        cols = torch.clamp_min(spherical_harmonics(sh_degree, dirs, shs, masks=valid) + 0.5, 0.0)  # [C, N, 3]
    else:
        cols = per_camera_colors(means, colors, viewmats, sh_degree, valid)  # [C, N, D]
    ids, offsets, tw, tpg = tile_lists(means2d, radii, depths, width, height, use_gsplat)
    render, alphas, sem, sem_alpha = FusedComposite.apply(
        means2d, conics, opacities, sem_opacities if has_sem else None, cols, sem_colors, backgrounds, ids,
        offsets, int(width), int(height), tw, block, warps, precision, rows,
    )  # fmt: skip
    C = viewmats.shape[0]
    info = {
        "batch_ids": None, "camera_ids": None, "gaussian_ids": None, "radii": radii, "means2d": means2d,
        "depths": depths, "conics": conics, "opacities": opacities[None].expand(C, -1),
        "tile_width": tw, "tile_height": (int(height) + TILE_SIZE - 1) // TILE_SIZE, "tiles_per_gauss": tpg,
        "flatten_ids": ids, "isect_offsets": offsets[:-1].reshape(C, -1, tw), "width": int(width),
        "height": int(height), "tile_size": TILE_SIZE, "n_batches": 1, "n_cameras": C,
    }  # fmt: skip
    if has_sem:
        info["sem_render"], info["sem_alphas"] = sem, sem_alpha
    return render, alphas, info
