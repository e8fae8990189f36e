"""blend_votes (one backward pass per view) against the obvious per-Gaussian weights (one channel per Gaussian)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pipeline.query.ceiling import labels_from_votes
from pipeline.render import rasterize
from pipeline.render.weights import blend_votes


def _scene(n: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([torch.rand(n, 2, generator=g) * 1.6 - 0.8, 2.0 + torch.rand(n, 1, generator=g)], 1)
    gauss = {"means": means, "quats": F.normalize(torch.randn(n, 4, generator=g), dim=-1),
             "scales": torch.log(0.05 + 0.15 * torch.rand(n, 3, generator=g))}
    opa = 0.2 + 0.75 * torch.rand(n, generator=g)
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]] * 2)
    w2c = torch.eye(4).repeat(2, 1, 1)
    w2c[1, 0, 3] = 0.2
    return gauss, opa, K, w2c


def test_blend_votes_equal_per_gaussian_weights():
    gauss, opa, K, w2c = _scene()
    n, W, H, C = len(opa), 32, 24, 3
    g = torch.Generator().manual_seed(1)
    maps = [torch.randint(-1, C, (H, W), generator=g) for _ in range(2)]  # -1 = ignored pixel
    votes = blend_votes(gauss, opa, K, w2c, maps, C, W, H)  # [N, C]
    ref = torch.zeros(n, C, dtype=torch.float64)
    for v, cls in enumerate(maps):
        # colour i = e_i: the rendered channel i at pixel p is Gaussian i's blending weight w_i(p)
        w, _, _ = rasterize(gauss["means"], gauss["quats"], torch.exp(gauss["scales"]), opa, torch.eye(n),
                            w2c[v:v + 1], K[v:v + 1], W, H, backgrounds=torch.zeros(1, n))  # [1, H, W, N]
        for k in range(C):
            ref[:, k] += w[0][cls == k].double().sum(0)
    assert float(ref.sum()) > 1.0  # the scene is drawn
    torch.testing.assert_close(votes.double(), ref, rtol=1e-4, atol=1e-5)
    lab = labels_from_votes(votes, min_weight=1e-3)
    drawn = ref.sum(1) >= 1e-3
    assert torch.equal(lab[drawn], ref.argmax(1)[drawn]) and bool((lab[~drawn] == -1).all())
