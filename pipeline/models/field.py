"""The Gaussian Feature Field m_i = F(phi(mu_i), c_i) (paper eq. 1): semantics as a function of geometry + colour.

Design notes (why, not what):
- Means are normalised into [-1, 1]^3 before the Fourier encoding, so the encoding's frequencies mean the same
  thing in every scene (NeRF encodes points in [-1, 1]). By default (contract) a cube holding the middle half of
  the Gaussians maps linearly onto the middle of that range and everything outside is contracted into the rest
  (mip-NeRF 360): on a table scene a 1st..99th-percentile box spanned the whole 7 m floor, so the 1 m of table
  with every object got 1/7 of the encoding and small objects blurred into their neighbours. contract=False is
  the earlier robust box (points outside clamped). Box and mode are buffers, so they travel in the state dict
  and a reloaded field encodes exactly as in training.
- Inputs (means and the SH-DC colour) are detached: the field must not drag geometry/appearance around through
  the high-frequency encoding (that would make positions chase semantics). Geometry still receives L_LD
  gradients through the semantic rasterization, where the Gaussians' shapes decide which pixels they cover.
- One trunk predicts every level's d channels (one output of L*d, level-major). A training step renders one
  level, so `forward(level=l)` evaluates only that level's rows of the last layer (same numbers as slicing the
  full output, less work).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.core.errors import InputError
from pipeline.models.gaussians import sh_dc_to_rgb


class FourierEncoding(nn.Module):
    """NeRF positional encoding of x in [-1,1]^3: [x, sin(pi 2^k x) for k<n, cos(pi 2^k x) for k<n].

    Output layout: [x (3), sin (n*3, frequency-major), cos (n*3)] -> 3 * (1 + 2n) channels.
    """

    def __init__(self, n_freqs: int = 10):
        super().__init__()
        self.n_freqs = int(n_freqs)
        self.register_buffer("freq_bands", math.pi * 2.0 ** torch.arange(self.n_freqs, dtype=torch.float32))

    @property
    def out_dim(self) -> int:
        return 3 * (1 + 2 * self.n_freqs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xb = x[:, None, :] * self.freq_bands[None, :, None]  # [N, F, 3]
        return torch.cat([x, torch.sin(xb).flatten(1), torch.cos(xb).flatten(1)], dim=1)  # [N, 3(1+2F)]


class GaussianFeatureField(nn.Module):
    """MLP decoder F: [phi(norm(mu)), rgb] -> L levels x d LD channels; `layers` Linear layers, ReLU between."""

    def __init__(self, n_freqs: int = 10, width: int = 128, layers: int = 3, n_levels: int = 3, dim: int = 16,
                 contract: bool = True):
        super().__init__()
        if layers < 2:
            raise ValueError("GaussianFeatureField needs at least 2 layers")
        self.pe = FourierEncoding(n_freqs)
        self.n_levels, self.dim = int(n_levels), int(dim)
        sizes = [self.pe.out_dim + 3] + [width] * (layers - 1) + [self.n_levels * self.dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.register_buffer("bbox_min", -torch.ones(3))
        self.register_buffer("bbox_max", torch.ones(3))
        self.register_buffer("out_shape", torch.tensor([self.n_levels, self.dim], dtype=torch.int64))
        self.register_buffer("contract", torch.tensor(bool(contract)))

    @torch.no_grad()
    def set_bounds(self, means: torch.Tensor, q: float = 0.01, pad: float = 0.05) -> None:
        """The encoding's box. contract = False: per-axis q / 1-q quantiles of the means, padded by `pad` of its
        extent. contract = True: a cube around the per-axis median whose half-size is the median Chebyshev
        distance of the means to it, times (1 + pad): half of the Gaussians fall inside and get the linear
        half of the encoding's range (see `normalise`). Sort-based, so it works for any N (torch.quantile
        does not)."""
        x = means.detach().float()
        n = len(x)
        srt = torch.sort(x, dim=0).values  # [N, 3]
        if bool(self.contract):
            c = srt[(n - 1) // 2]  # [3] per-axis median
            r = torch.sort((x - c).abs().amax(dim=1)).values[(n - 1) // 2].clamp_min(1e-6) * (1.0 + pad)
            self.bbox_min.copy_(c - r)
            self.bbox_max.copy_(c + r)
            return
        lo = srt[int(math.floor(q * (n - 1)))]
        hi = srt[int(math.ceil((1.0 - q) * (n - 1)))]
        ext = (hi - lo).clamp_min(1e-6)
        self.bbox_min.copy_(lo - pad * ext)
        self.bbox_max.copy_(hi + pad * ext)

    def normalise(self, means: torch.Tensor) -> torch.Tensor:
        """World means -> [-1, 1]^3. contract = False: linear inside the box, clamped outside. contract = True
        (mip-NeRF 360's contraction in the box's max norm): the box maps linearly onto [-1/2, 1/2]^3 and the
        space outside it smoothly onto the rest, so the scene's dense middle gets the encoding's resolution and
        far floor or floaters still get distinct (not clamped) codes."""
        x = 2.0 * (means - self.bbox_min) / (self.bbox_max - self.bbox_min) - 1.0  # [N, 3]
        if not bool(self.contract):
            return x.clamp(-1.0, 1.0)
        n = x.abs().amax(dim=1, keepdim=True).clamp_min(1e-12)  # [N, 1] Chebyshev norm
        return 0.5 * torch.where(n <= 1.0, x, (2.0 - 1.0 / n) * x / n)  # [N, 3]

    def forward(self, means: torch.Tensor, sh0: torch.Tensor, level: int | None = None) -> torch.Tensor:
        """m_i for every Gaussian: [N, L, d], or [N, d] for one `level` (index into the configured levels)."""
        n = means.shape[0]
        rgb = sh_dc_to_rgb(sh0.detach().reshape(n, 3)).clamp(0.0, 1.0)  # [N, 3] rendered DC colour
        h = torch.cat([self.pe(self.normalise(means.detach())), rgb], dim=1)  # [N, 3(1+2F)+3]
        for lin in self.layers[:-1]:
            h = F.relu(lin(h))  # [N, W]
        last = self.layers[-1]
        if level is None:
            return last(h).view(n, self.n_levels, self.dim)  # [N, L, d]
        rows = slice(level * self.dim, (level + 1) * self.dim)
        return F.linear(h, last.weight[rows], last.bias[rows])  # [N, d]

    def state_arrays(self) -> dict[str, np.ndarray]:
        """The state dict as numpy arrays (no pickles): what stage 1 stores."""
        return {k: v.detach().cpu().numpy().copy() for k, v in self.state_dict().items()}

    @classmethod
    def from_arrays(cls, state: Mapping[str, np.ndarray], device: torch.device | str = "cpu",
                    source: str = "field_state") -> "GaussianFeatureField":
        """Rebuild a field from `state_arrays()`; the architecture is read back from the array shapes."""
        try:
            n_freqs = int(np.asarray(state["pe.freq_bands"]).shape[0])
            n_levels, dim = (int(v) for v in np.asarray(state["out_shape"]))
            n_layers = len([k for k in state if k.startswith("layers.") and k.endswith(".weight")])
            width = int(np.asarray(state["layers.0.weight"]).shape[0])
            contract = bool(np.asarray(state["contract"]))
        except KeyError as e:
            raise InputError(f"{source}: missing field array {e.args[0]!r}") from None
        field = cls(n_freqs=n_freqs, width=width, layers=n_layers, n_levels=n_levels, dim=dim, contract=contract)
        try:
            field.load_state_dict({k: torch.as_tensor(np.asarray(v)) for k, v in state.items()})
        except RuntimeError as e:
            raise InputError(f"{source}: field arrays do not match the architecture ({str(e).splitlines()[0]})") \
                from None
        return field.to(device)


class PerGaussianFeatures(nn.Module):
    """Stand-in for the field in the "w/o Gaussian Feature Field" ablation (stage1.ablation.feature_source =
    per_gaussian): the LD features are an independent learnable tensor `ld_features` [N, L, d] in the Gaussian
    ParameterDict (so densification keeps it in step), and this module owns no weights. It only records L and d,
    so code that takes "a field" (`render_ld`, `gaussian_ld_features`) dispatches on its type and reads the
    Gaussians' own features instead of calling an MLP (`pipeline.train.stage1_eval.ld_features_of`)."""

    def __init__(self, n_levels: int = 3, dim: int = 16):
        super().__init__()
        self.n_levels, self.dim = int(n_levels), int(dim)

    def set_bounds(self, means: torch.Tensor, q: float = 0.01, pad: float = 0.05) -> None:
        """No box to fit: kept so the trainer treats both feature sources alike."""

    def features(self, ld_features: torch.Tensor, level: int | None = None) -> torch.Tensor:
        """[N, L, d] -> all levels, or [N, d] for one `level`."""
        return ld_features if level is None else ld_features[:, level]

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {}  # nothing to store: the features are per-Gaussian arrays
