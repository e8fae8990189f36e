"""Codebook attention (paper §3.3): retrieve a 512-D language feature from a d-D rendered LD feature.

    A = softmax(Q(m) K(S)^T / sqrt(d_h))  [P, Nc],    L_hat = A V(S)  [P, D],    V(S) = S / |S| (row-normalised)

S is the learnable structured codebook (k-means centroids of the CLIP features, or seeded random unit rows for the
"w/o structured codebook" ablation). `MLPDecoder` is the "w/o attention" ablation with the same forward signature.

`FoldedAttention` is the inference form used by queries: Q and K are linear, so Q(m) K(S)^T = m (W_q^T K(S)^T) +
b_q K(S)^T collapses into ONE [d, Nc] matrix and an [Nc] bias, and any text score of the (normalised) language
feature follows from the attention weights alone:

    L_hat . t = A (V t)            (V t is [Nc, T], computed once per query set)
    |L_hat|^2 = A G A^T,  G = V V^T  ([Nc, Nc])

so relevancy never materialises a 512-D map. `CodebookAttention.forward` is the direct (reference) path.

`stage2.decoder` names an entry of DECODERS: a module class that says how stage 2 builds and optimises it
(`for_stage2`, `param_groups`) and how it is stored (`shape`, `from_state`; see DecoderState). A new decoder is one
more class and entry here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipeline.core.params import choices


def random_codebook(n_codes: int, dim: int, seed: int) -> np.ndarray:
    """Seeded unit-Gaussian rows [n_codes, dim] float32: the random codebook of the ablation (same size as S)."""
    g = torch.Generator().manual_seed(int(seed))
    s = torch.randn(n_codes, dim, generator=g, dtype=torch.float64)                # [Nc, D]
    return F.normalize(s, dim=-1).to(torch.float32).numpy()


def _init_linear(lin: nn.Linear, g: torch.Generator) -> None:
    """torch's default Linear init (U(+-1/sqrt(fan_in)) for weight and bias) but from an explicit generator."""
    bound = 1.0 / math.sqrt(lin.in_features)
    with torch.no_grad():
        lin.weight.uniform_(-bound, bound, generator=g)
        lin.bias.uniform_(-bound, bound, generator=g)


def attention_entropy(attn: Tensor, eps: float = 1e-12) -> Tensor:
    """Mean over queries of -sum_j A_ij log A_ij (paper's L_entropy). attn [..., Nc] -> scalar.

    log is taken of A clamped to eps so exact zeros (fp underflow of the softmax) give 0, not NaN.
    """
    a = attn.reshape(-1, attn.shape[-1])                                          # [P, Nc]
    return -(a * a.clamp_min(eps).log()).sum(dim=-1).mean()


class CodebookAttention(nn.Module):
    """L_hat = softmax(Q(m) K(S)^T / sqrt(d_h)) V(S). forward(m [..., d]) -> (L_hat [..., D], A [..., Nc])."""

    kind: ClassVar[str] = "attention"

    def __init__(self, d: int, D: int, n_codes: int, d_h: int = 128, codebook_init: np.ndarray | None = None,
                 seed: int = 0):
        super().__init__()
        self.d, self.D, self.n_codes, self.d_h = int(d), int(D), int(n_codes), int(d_h)
        if codebook_init is None:
            codebook_init = random_codebook(n_codes, D, seed)
        init = np.asarray(codebook_init, dtype=np.float32)
        if init.shape != (n_codes, D):
            raise ValueError(f"codebook_init must be [{n_codes}, {D}], got {init.shape}")
        self.codebook = nn.Parameter(torch.from_numpy(init.copy()))               # S [Nc, D]
        self.q = nn.Linear(d, d_h)
        self.k = nn.Linear(D, d_h)
        g = torch.Generator().manual_seed(int(seed) + 1)
        _init_linear(self.q, g)
        _init_linear(self.k, g)

    @torch.no_grad()
    def init_nearest_centroid(self, centers: Tensor, sigma2: float, rest: float = 0.01) -> None:
        """Start Q and K as the soft nearest-centroid rule in LD space: A_j(m) = softmax_j(-|m - c_j|^2 / 2 sigma2).

        Why: Q(m).K(S_j) = m.c_j - |c_j|^2 / 2 (+ a term in m alone, which softmax ignores) needs Q(m) = s [m, 1]
        in its first d + 1 rows and K(S_j) = [c_j, -|c_j|^2 / 2] there; K is affine in S_j, so its first d + 1
        rows are the minimum-norm exact solution of those Nc equations (Nc <= D + 1). With s^2 / sqrt(d_h) =
        1 / sigma2 the logits are the Gaussian assignment's. Randomly initialised attention starts near uniform
        and mixes every entry; this starts where the codebook came from (each entry = one cluster, c_j its LD
        centre), and training refines it. The remaining d_h - d - 1 rows keep their random init times `rest`.
        centers [Nc, d]: the LD centre of each entry; sigma2 > 0.
        """
        nc, d = centers.shape
        if nc != self.n_codes or d != self.d or self.d_h < d + 1:
            raise ValueError(f"init_nearest_centroid: centers {tuple(centers.shape)}, n_codes {self.n_codes}, "
                             f"d {self.d}, d_h {self.d_h} (needs d_h >= d + 1)")
        c = centers.double()                                                            # [Nc, d]
        target = torch.cat([c, -0.5 * (c * c).sum(1, keepdim=True)], dim=1)             # [Nc, d+1]
        s1 = torch.cat([self.codebook.double(), torch.ones(nc, 1, dtype=torch.float64)], dim=1)  # [Nc, D+1]
        sol = torch.linalg.pinv(s1) @ target                                            # [D+1, d+1] min-norm
        scale = math.sqrt(math.sqrt(self.d_h) / float(sigma2))
        wq, bq, wk, bk = self.q.weight, self.q.bias, self.k.weight, self.k.bias
        for t in (wq, bq, wk, bk):
            t.mul_(rest)
        wq[:d + 1].zero_()
        bq[:d + 1].zero_()
        wq[:d, :d] = scale * torch.eye(d, dtype=wq.dtype)
        bq[d] = scale
        wk[:d + 1] = sol[:-1].T.to(wk.dtype)                                            # [d+1, D]
        bk[:d + 1] = sol[-1].to(bk.dtype)                                               # [d+1]

    def values(self) -> Tensor:
        """V(S): row-normalised codebook [Nc, D] (unit rows, so |L_hat| <= 1)."""
        return F.normalize(self.codebook, dim=-1)

    def attention(self, m: Tensor) -> Tensor:
        """A [..., Nc] for queries m [..., d]."""
        keys = self.k(self.codebook)                                              # [Nc, d_h]
        logits = self.q(m) @ keys.T / math.sqrt(self.d_h)                         # [..., Nc]
        return torch.softmax(logits, dim=-1)

    def forward(self, m: Tensor) -> tuple[Tensor, Tensor]:
        a = self.attention(m)                                                     # [..., Nc]
        return a @ self.values(), a                                               # [..., D], [..., Nc]

    @classmethod
    def for_stage2(cls, cfg: Any, d: int, D: int, codebook: np.ndarray, seed: int) -> "CodebookAttention":
        """The k-means codebook as S (or, codebook_init: random, seeded random rows of its size)."""
        init = codebook if cfg.codebook_init == "kmeans" else random_codebook(codebook.shape[0], D, seed)
        return cls(d, D, codebook.shape[0], cfg.d_h, codebook_init=init, seed=seed)

    def param_groups(self, cfg: Any) -> list[dict]:
        return [{"params": [*self.q.parameters(), *self.k.parameters()], "lr": cfg.lr},
                {"params": [self.codebook], "lr": cfg.lr_codebook}]

    def shape(self) -> dict[str, int]:
        return {"n_codes": self.n_codes, "d_h": self.d_h}

    @classmethod
    def from_state(cls, st: "DecoderState") -> "CodebookAttention":
        return cls(st.d, st.D, st.n_codes, st.d_h, codebook_init=st.arrays["codebook"])


class MLPDecoder(nn.Module):
    """3-layer MLP d -> hidden -> hidden -> D ("w/o attention" ablation). forward(m) -> (L_hat [..., D], None)."""

    kind: ClassVar[str] = "mlp"

    def __init__(self, d: int, D: int, hidden: int = 256, seed: int = 0):
        super().__init__()
        self.d, self.D, self.hidden = int(d), int(D), int(hidden)
        self.l1, self.l2, self.l3 = nn.Linear(d, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, D)
        g = torch.Generator().manual_seed(int(seed) + 1)
        for lin in (self.l1, self.l2, self.l3):
            _init_linear(lin, g)

    def forward(self, m: Tensor) -> tuple[Tensor, None]:
        h = F.relu(self.l1(m))                                                    # [..., hidden]
        h = F.relu(self.l2(h))                                                    # [..., hidden]
        return self.l3(h), None                                                   # [..., D]

    @classmethod
    def for_stage2(cls, cfg: Any, d: int, D: int, codebook: np.ndarray, seed: int) -> "MLPDecoder":
        return cls(d, D, cfg.mlp_hidden, seed=seed)

    def param_groups(self, cfg: Any) -> list[dict]:
        return [{"params": list(self.parameters()), "lr": cfg.lr}]

    def shape(self) -> dict[str, int]:
        return {"hidden": self.hidden}

    @classmethod
    def from_state(cls, st: "DecoderState") -> "MLPDecoder":
        return cls(st.d, st.D, st.hidden)


class Decoder(Protocol):
    """What every entry of DECODERS is: an nn.Module m [..., d] -> (L_hat [..., D], A [..., Nc] or None)."""

    kind: ClassVar[str]
    d: int
    D: int

    def __call__(self, m: Tensor) -> tuple[Tensor, Tensor | None]: ...

    @classmethod
    def for_stage2(cls, cfg: Any, d: int, D: int, codebook: np.ndarray, seed: int) -> "Decoder":
        """Built for training from the stage-2 settings (pipeline.train.stage2.Stage2Config) and codebook [Nc, D]."""
        ...

    def param_groups(self, cfg: Any) -> list[dict]:
        """Adam's parameter groups, with their learning rates from the stage-2 settings."""
        ...

    def shape(self) -> dict[str, int]:
        """Its sizes among DecoderState's fields (the others stay 0)."""
        ...

    @classmethod
    def from_state(cls, st: "DecoderState") -> "Decoder":
        """An untrained module of the stored sizes (DecoderState.to_module loads the weights)."""
        ...


DECODERS: dict[str, type[Decoder]] = {c.kind: c for c in (CodebookAttention, MLPDecoder)}
DecoderName = choices(DECODERS)  # the `stage2.decoder` setting


@dataclass(frozen=True)
class DecoderState:
    """A trained decoder as plain arrays (what stage 2 stores and the query stage rebuilds from); the one place
    its fields are named: stage2.zarr's attrs["decoders"][level] is `meta()`, its decoder.<level>.* arrays `arrays`.

    `arrays` is the module's state_dict as float32 numpy: attention: codebook [Nc, D], q.weight [d_h, d], q.bias
    [d_h], k.weight [d_h, D], k.bias [d_h]; mlp: l{1,2,3}.{weight,bias}.
    """

    kind: str             # a name in DECODERS
    d: int
    D: int
    n_codes: int = 0      # codebook size (attention); 0 for mlp
    d_h: int = 0          # attention hidden dim; 0 for mlp
    hidden: int = 0       # mlp hidden width; 0 for attention
    arrays: Mapping[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def from_module(module: Decoder) -> "DecoderState":
        arrays = {k: v.detach().to("cpu", torch.float32).numpy().copy() for k, v in module.state_dict().items()}
        return DecoderState(module.kind, module.d, module.D, arrays=arrays, **module.shape())

    def meta(self) -> dict[str, Any]:
        """Every field but the arrays, in field order (JSON: the store's attrs)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "arrays"}

    @staticmethod
    def from_meta(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> "DecoderState":
        names = [f.name for f in fields(DecoderState) if f.name != "arrays"]
        return DecoderState(**{k: meta[k] for k in names if k in meta}, arrays=arrays)

    def to_module(self, device: str | torch.device = "cpu") -> Decoder:
        if self.kind not in DECODERS:
            raise ValueError(f"unknown decoder kind {self.kind!r} (known: {', '.join(DECODERS)})")
        mod = DECODERS[self.kind].from_state(self)
        mod.load_state_dict({k: torch.from_numpy(np.asarray(v, dtype=np.float32)) for k, v in self.arrays.items()})
        return mod.to(device).eval()


class FoldedAttention:
    """Inference form of a trained CodebookAttention (no grad): logits = m @ w + b with w = W_q^T K(S)^T / sqrt(d_h).

    dtype: float16 on CUDA by default (the fast path), float32 elsewhere. All methods take m [..., d] and keep the
    leading shape.
    """

    def __init__(self, module: CodebookAttention, dtype: torch.dtype | None = None):
        p = module.codebook
        if dtype is None:
            dtype = torch.float16 if p.device.type == "cuda" else torch.float32
        self.dtype, self.device = dtype, p.device
        with torch.no_grad():
            keys = module.k(module.codebook).double() / math.sqrt(module.d_h)      # [Nc, d_h]
            w = module.q.weight.double().T @ keys.T                                 # [d, Nc]
            b = module.q.bias.double() @ keys.T                                     # [Nc]
            v = F.normalize(module.codebook.double(), dim=-1)                       # [Nc, D]
            self.w, self.b = w.to(dtype), b.to(dtype)
            self.values = v.to(dtype)                                               # [Nc, D]
            self.gram = (v @ v.T).to(dtype)                                         # [Nc, Nc]
        self.n_codes, self.D = v.shape

    def weights(self, m: Tensor) -> Tensor:
        """A [..., Nc]."""
        logits = torch.addmm(self.b, m.reshape(-1, m.shape[-1]).to(self.dtype), self.w)   # [P, Nc]
        return torch.softmax(logits, dim=-1).reshape(*m.shape[:-1], self.n_codes)

    def features(self, m: Tensor, normalize: bool = True) -> Tensor:
        """L_hat [..., D] (unit rows if normalize). Materialises the D-dim map: use `scores` for relevancy.

        Normalising scales A's rows by 1/|L_hat| (from the Gram matrix) before the one [.., Nc] x [Nc, D] product,
        so the D-dim map is written once and never re-read.
        """
        a = self.weights(m)                                                         # [..., Nc]
        if normalize:
            a = a * self._inv_norm(a)
        return a @ self.values                                                      # [..., D]

    def _inv_norm(self, a: Tensor) -> Tensor:
        """1 / |A V| per row [..., 1], via |A V|^2 = A G A^T."""
        n2 = ((a @ self.gram) * a).sum(dim=-1, keepdim=True)                        # [..., 1]
        return torch.rsqrt(n2.float().clamp_min(1e-24)).to(a.dtype)

    def text_table(self, text: Tensor) -> Tensor:
        """V t^T [Nc, T] for unit text embeddings text [T, D] (computed once per query set)."""
        return (self.values.double() @ text.to(self.device, torch.float64).T).to(self.dtype)

    def scores(self, m: Tensor, table: Tensor, normalize: bool = True) -> Tensor:
        """Dot products of the (unit, if normalize) language feature with each text: [..., T], from A alone."""
        a = self.weights(m)                                                         # [..., Nc]
        s = a @ table                                                               # [..., T]
        return s * self._inv_norm(a) if normalize else s
