"""Shape checks and colour preparation shared by the torch backend and the dense reference."""

from __future__ import annotations

from torch import Tensor

from pipeline.render.sh import sh_to_rgb


def check_inputs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    sh_degree: int | None,
    backgrounds: Tensor | None,
) -> None:
    """Raise ValueError naming the first argument whose shape, dtype or device is off (a caller bug)."""
    N = means.shape[0] if means.dim() == 2 else -1
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"rasterize: means must be [N, 3], got {tuple(means.shape)}")
    C = viewmats.shape[0] if viewmats.dim() == 3 else -1
    expect = {
        "quats": (quats, (N, 4)),
        "scales": (scales, (N, 3)),
        "opacities": (opacities, (N,)),
        "viewmats": (viewmats, (C, 4, 4)),
        "Ks": (Ks, (C, 3, 3)),
    }
    for name, (t, shape) in expect.items():
        if tuple(t.shape) != shape:
            raise ValueError(f"rasterize: {name} must be {shape}, got {tuple(t.shape)}")
    if sh_degree is None:
        if colors.dim() != 2 or colors.shape[0] != N or colors.shape[1] < 1:
            raise ValueError(f"rasterize: colors must be [N={N}, D>=1] (sh_degree=None), got {tuple(colors.shape)}")
        D = colors.shape[1]
    else:
        if colors.dim() != 3 or colors.shape[0] != N or colors.shape[2] != 3:
            raise ValueError(f"rasterize: SH colors must be [N={N}, K, 3], got {tuple(colors.shape)}")
        if colors.shape[1] < (sh_degree + 1) ** 2:
            raise ValueError(f"rasterize: sh_degree={sh_degree} needs K>={(sh_degree + 1) ** 2}, got {colors.shape[1]}")
        D = 3
    if backgrounds is not None and tuple(backgrounds.shape) != (C, D):
        raise ValueError(f"rasterize: backgrounds must be [C={C}, D={D}], got {tuple(backgrounds.shape)}")
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise ValueError(f"rasterize: width/height must be positive ints, got {width}x{height}")
    tensors = [means, quats, scales, opacities, colors, viewmats, Ks] + ([backgrounds] if backgrounds is not None else [])
    if len({t.device for t in tensors}) != 1:
        raise ValueError("rasterize: all tensors must be on one device")
    if len({t.dtype for t in tensors}) != 1 or not means.is_floating_point():
        raise ValueError(f"rasterize: all tensors must share one float dtype, got {sorted({str(t.dtype) for t in tensors})}")


def per_camera_colors(
    means: Tensor, colors: Tensor, viewmats: Tensor, sh_degree: int | None, valid: Tensor
) -> Tensor:
    """[C, N, D] colours to composite: the given features broadcast, or SH evaluated towards each camera."""
    C, N = valid.shape
    if sh_degree is None:
        return colors[None, :, :].expand(C, N, colors.shape[-1])  # [C, N, D]
    return sh_to_rgb(sh_degree, means, colors, viewmats, valid)  # [C, N, 3]
