"""SuperGF-dense: a dense local-descriptor map -> one global descriptor (eqs. 1, 6, 7)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import nn

from supergf.models.base import GlobalHead, InputKind, config_of
from supergf.models.gem import GeM
from supergf.models.transformer import SkipEncoder
from supergf.models.vlad import kmeans
from supergf.models.whitening import Whitening


class SuperGFDense(GlobalHead):
    """Tokenizer (7x7 conv, ReLU, + position embedding), skip-connected ViT encoder, MLP, GeM, L2.

    in_dim:           D' of the dense map (xfeat 64, dense SIFT / SuperPoint / ALIKED 128).
    dim:              token width D (paper 512).
    depth, heads, mlp_dim: encoder layers, attention heads and MLP hidden width (paper 3, 8, 1024).
    out_dim:          descriptor length (paper 1024).
    tokenizer_stride: stride of the 7x7 conv (paper 2: H/8 -> H/16).
    train_size:       (W, H) of the images the position embedding is learned at; other sizes get
                      it bilinearly resized to their token grid.
    dense_stride:     image pixels per dense cell of the frontend (8).
    token_centring:   share of the way each image's mean tokenizer response, per channel, is moved
                      to the training images' (`fit_token_means`) before the ReLU; 0: none
                      (the paper). Not in the paper: docs/model.md.
    """

    input_kind: InputKind = "dense"
    bf16_parts = ("encoder",)  # the tokenizer stays fp32 (`tokens`), so do GeM and the whitening

    def __init__(
        self,
        *,
        in_dim: int,
        dim: int = 512,
        depth: int = 3,
        heads: int = 8,
        mlp_dim: int = 1024,
        out_dim: int = 1024,
        tokenizer_stride: int = 2,
        train_size: tuple[int, int] = (640, 480),
        dense_stride: int = 8,
        gem_p: float = 3.0,
        whiten: bool = False,
        token_centring: float = 0.0,
    ) -> None:
        super().__init__()
        self.config = config_of(locals())
        self.tokenizer = nn.Conv2d(in_dim, dim, kernel_size=7, stride=tokenizer_stride, padding=3)
        grid_h, grid_w = (math.ceil(math.ceil(s / dense_stride) / tokenizer_stride) for s in train_size[::-1])
        self.position = nn.Parameter(torch.randn(1, dim, grid_h, grid_w) * 0.02)
        self.encoder = SkipEncoder(dim=dim, depth=depth, heads=heads, mlp_dim=mlp_dim, out_dim=out_dim)
        self.gem = GeM(p=gem_p)
        self.whitening = Whitening(out_dim) if whiten else None
        if token_centring:
            self.register_buffer("token_means", torch.zeros(dim))

    @property
    def out_dim(self) -> int:
        return int(self.config["out_dim"])

    @torch.no_grad()
    def initialise(self, cells: torch.Tensor, *, quantile: float = 0.5) -> SuperGFDense:
        """Data-dependent start from dense-map cells (M, in_dim), like NetVLAD's k-means vocabulary.

        Each tokenizer channel k becomes a detector of one k-means centre c_k: it averages
        beta_k * c_k . x over the stride x stride cells its token covers (the taps that tile the
        map) and subtracts beta_k * tau_k, where tau_k is the `quantile` of c_k . x over the sample
        and beta_k = 1 / (max - tau_k), so the ReLU keeps the cells nearer c_k than usual, at most 1.
        A random 7x7 start mixes 49 cells at random (docs/model.md has both measured)."""
        norms = cells.norm(dim=1)
        cells = cells[norms > 0.5 * norms.median()].float()  # dense SIFT's flat cells are ~0
        centres = F.normalize(kmeans(cells, clusters=self.tokenizer.out_channels), dim=1)
        similarity = cells @ centres.T
        tau = similarity.quantile(quantile, dim=0)
        beta = 1.0 / (similarity.max(dim=0).values - tau).clamp(min=1e-3)
        stride = self.config["tokenizer_stride"]
        centre = self.tokenizer.kernel_size[0] // 2
        self.tokenizer.weight.zero_()
        taps = slice(centre, centre + stride)
        self.tokenizer.weight[:, :, taps, taps] = (beta[:, None] * centres / stride**2)[:, :, None, None]
        self.tokenizer.bias.copy_(-beta * tau)
        return self

    @torch.no_grad()
    def fit_token_means(self, maps: Iterable[torch.Tensor]) -> None:
        """token_means: the tokenizer's response per channel, averaged over the cells of each image
        and then over the images of `maps` ((B, in_dim, h, w) batches)."""
        per_image = torch.cat([self.tokenizer(batch.float()).mean(dim=(2, 3)) for batch in maps])
        self.token_means.copy_(per_image.mean(dim=0))

    def load_body_from(self, other: SuperGFDense) -> SuperGFDense:
        """Every tensor of `other`, a head that differs from this one at most in token_centring;
        this head's token means are left to be fitted (fit_token_means)."""
        if {**other.config, "token_centring": 0.0} != {**self.config, "token_centring": 0.0}:
            raise ValueError(f"SuperGFDense({other.config}) differs from SuperGFDense({self.config}) "
                             "in more than token_centring")
        body = {k: v for k, v in other.state_dict().items() if k != "token_means"}
        self.load_state_dict({**self.state_dict(), **body})
        return self

    def tokens(self, dense: torch.Tensor) -> torch.Tensor:
        """T_raw of eq. 1: dense (B, in_dim, h, w) -> tokens (B, ceil(h/s) * ceil(w/s), dim).

        The tokenizer runs in fp32 under bf16 autocast too: its detectors threshold a cosine
        (bias ~ -weight . centre), and bf16 rounding of that difference flips which cells pass the
        ReLU (descriptor cosine to fp32 fell to 0.91 on the tiny town; 0.998 with this guard).
        """
        with torch.autocast(dense.device.type, enabled=False):
            response = self.tokenizer(dense.float())
            if self.config["token_centring"]:
                shift = self.token_means - response.mean(dim=(2, 3))
                response = response + self.config["token_centring"] * shift[..., None, None]
            raw = F.relu(response)
        position = self.position
        if position.shape[-2:] != raw.shape[-2:]:
            position = F.interpolate(position, size=raw.shape[-2:], mode="bilinear", align_corners=False)
        return (raw + position).flatten(2).transpose(1, 2)

    def forward(self, dense: torch.Tensor) -> torch.Tensor:
        """dense (B, in_dim, h, w), any h, w >= 1 -> descriptors (B, out_dim), unit L2 norm."""
        if dense.ndim != 4:
            raise ValueError(f"SuperGFDense expects a (B, {self.in_dim}, h, w) map, got {tuple(dense.shape)}")
        self.check_dim(dense.shape[1])
        return F.normalize(self.whitened(self.pooled(dense)), dim=-1)

    def pooled(self, dense: torch.Tensor) -> torch.Tensor:
        """GeM of T_out (eq. 7 before the L2 normalisation): (B, out_dim)."""
        return self.gem(self.encoder(self.tokens(dense)))
