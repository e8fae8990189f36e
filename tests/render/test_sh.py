"""SH evaluation: same bases, signs and constants as gsplat (its pure-torch reference runs on CPU)."""

from __future__ import annotations

import pytest
import torch

from pipeline.render.sh import eval_sh, num_sh_bases, sh_bases, sh_to_rgb

gs_torch = pytest.importorskip("gsplat.cuda._torch_impl")


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_bases_match_gsplat(degree: int) -> None:
    g = torch.Generator().manual_seed(degree)
    dirs = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    ours = sh_bases(degree, dirs)
    theirs = gs_torch._eval_sh_bases_fast(num_sh_bases(degree), dirs)
    assert ours.shape == (50, num_sh_bases(degree))
    torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_eval_sh_matches_gsplat_with_extra_coeffs(degree: int) -> None:
    g = torch.Generator().manual_seed(10 + degree)
    dirs = torch.randn(40, 3, generator=g, dtype=torch.float64) * 3.0  # not unit: both normalise
    coeffs = torch.randn(40, 16, 3, generator=g, dtype=torch.float64)  # K=16 >= (degree+1)^2
    torch.testing.assert_close(
        eval_sh(degree, dirs, coeffs), gs_torch._spherical_harmonics(degree, dirs, coeffs), rtol=1e-12, atol=1e-12
    )


def test_sh_to_rgb_uses_camera_centre_offset_and_clamp() -> None:
    g = torch.Generator().manual_seed(3)
    means = torch.randn(7, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)
    coeffs = torch.randn(7, 16, 3, generator=g, dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)
    vm[:3, 3] = torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64)  # camera centre = -t for R = I
    valid = torch.ones(1, 7, dtype=torch.bool)
    valid[0, 2] = False
    rgb = sh_to_rgb(3, means, coeffs, vm[None], valid)
    campos = -vm[:3, 3]
    expect = torch.clamp_min(gs_torch._spherical_harmonics(3, means - campos, coeffs) + 0.5, 0.0)
    torch.testing.assert_close(rgb[0, valid[0]], expect[valid[0]], rtol=1e-12, atol=1e-12)
    assert torch.all(rgb[0, 2] == 0.5)  # culled: no SH evaluated, as gsplat's masks
    dark = coeffs.clone()
    dark[:, 0] = -10.0  # raw SH far below -0.5
    assert torch.all(sh_to_rgb(3, means, dark, vm[None], valid)[valid] == 0)  # clamp_min(0) after +0.5


def test_bad_degree_and_too_few_coeffs() -> None:
    with pytest.raises(ValueError):
        sh_bases(5, torch.ones(1, 3))
    with pytest.raises(ValueError):
        eval_sh(3, torch.ones(1, 3), torch.ones(1, 9, 3))
