"""The DINOv2 ViT in plain torch: the arithmetic of ``transformers``' Dinov2(WithRegisters)Model,
without importing ``transformers``.

Why our own: importing ``transformers``' DINOv2 pulls in ``torch._dynamo``, ``sympy`` and
``torch.distributed.tensor`` (about 1.6 s warm, several seconds cold), which is a tenth of the
8x budget of extracting a 120 s bag. This module imports nothing beyond torch.

Same bits, by construction:
- **Forward.** The same torch calls in the same order on the same shapes: the patch convolution
  (input cast to the weight's dtype), CLS then position embeddings (bicubic interpolation in
  float32, antialiased with registers, not without, as each upstream model does), registers
  after CLS, pre-norm blocks with ``F.scaled_dot_product_attention`` (scale ``head_dim**-0.5``),
  LayerScale, exact GELU, the final LayerNorm. Under ``torch.autocast`` the same ops cast.
- **Parameter names** are ``transformers`` 5.x's (``encoder.layer.N.attention.q_proj`` ...),
  so a snapshot loads by the backbone's key mapping. The training-only ``mask_token`` is left out.
- **Random init** (:func:`random_init`) consumes the global generator exactly as
  ``transformers``' constructor and ``post_init`` do: construction in the same module order (the
  default inits of ``nn.Conv2d``/``nn.Linear``, ``torch.randn`` for the position table), then,
  per block, ``normal_`` then ``trunc_normal_`` (std 0.02) on each Linear weight, then the patch
  convolution, the position table and CLS. A seeded ``random-vit`` is the same weights as before.

tests/visual/test_vit.py checks all three against ``transformers`` where it is installed (a test
dependency only).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

INIT_STD = 0.02  # transformers' initializer_range for DINOv2
LAYER_NORM_EPS = 1e-6


class PatchEmbeddings(nn.Module):
    def __init__(self, hidden: int, patch: int) -> None:
        super().__init__()
        self.patch = patch
        self.projection = nn.Conv2d(3, hidden, kernel_size=patch, stride=patch)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        x = pixel_values.to(self.projection.weight.dtype)
        return self.projection(x).flatten(2).transpose(1, 2)


class Embeddings(nn.Module):
    def __init__(self, hidden: int, patch: int, pos_grid: int, registers: int) -> None:
        super().__init__()
        # parameter creation in transformers' order: the RNG is consumed by the convolution's
        # default init, then by randn of the position table
        self.cls_token = nn.Parameter(torch.zeros(1, 1, hidden))
        self.patch_embeddings = PatchEmbeddings(hidden, patch)
        self.position_embeddings = nn.Parameter(torch.randn(1, pos_grid * pos_grid + 1, hidden))
        self.registers = registers
        if registers:
            self.register_tokens = nn.Parameter(torch.zeros(1, registers, hidden))
        self.pos_grid = pos_grid
        self.patch = patch

    def interpolate_pos_encoding(self, embeddings: torch.Tensor, height: int, width: int
                                 ) -> torch.Tensor:
        num_patches = embeddings.shape[1] - 1
        num_positions = self.position_embeddings.shape[1] - 1
        if num_patches == num_positions and height == width:
            return self.position_embeddings
        dim = embeddings.shape[-1]
        cls_pos = self.position_embeddings[:, :1]
        grid = self.position_embeddings[:, 1:].reshape(1, self.pos_grid, self.pos_grid, dim)
        grid = grid.permute(0, 3, 1, 2)
        target = grid.dtype
        grid = F.interpolate(grid.to(torch.float32), size=(height // self.patch,
                                                           width // self.patch),
                             mode="bicubic", align_corners=False,
                             antialias=bool(self.registers)).to(dtype=target)
        grid = grid.permute(0, 2, 3, 1).view(1, -1, dim)
        return torch.cat((cls_pos, grid), dim=1)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = pixel_values.shape
        emb = self.patch_embeddings(pixel_values)
        emb = torch.cat((self.cls_token.expand(batch, -1, -1), emb), dim=1)
        emb = emb + self.interpolate_pos_encoding(emb, height, width)
        if self.registers:
            emb = torch.cat((emb[:, :1], self.register_tokens.expand(batch, -1, -1),
                             emb[:, 1:]), dim=1)
        return emb


class Attention(nn.Module):
    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.head_dim = hidden // heads
        self.scaling = self.head_dim ** -0.5
        self.q_proj = nn.Linear(hidden, hidden)
        self.k_proj = nn.Linear(hidden, hidden)
        self.v_proj = nn.Linear(hidden, hidden)
        self.o_proj = nn.Linear(hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = (*x.shape[:-1], -1, self.head_dim)
        q = self.q_proj(x).view(shape).transpose(1, 2)
        k = self.k_proj(x).view(shape).transpose(1, 2)
        v = self.v_proj(x).view(shape).transpose(1, 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=None, dropout_p=0.0,
                                             scale=self.scaling, is_causal=False)
        out = out.transpose(1, 2).contiguous()
        return self.o_proj(out.reshape(*x.shape[:-1], -1).contiguous())


class LayerScale(nn.Module):
    def __init__(self, hidden: int, value: float) -> None:
        super().__init__()
        self.lambda1 = nn.Parameter(value * torch.ones(hidden))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.lambda1


class MLP(nn.Module):
    def __init__(self, hidden: int, ratio: int = 4) -> None:
        super().__init__()
        self.fc1 = nn.Linear(hidden, hidden * ratio)
        self.fc2 = nn.Linear(hidden * ratio, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Layer(nn.Module):
    def __init__(self, hidden: int, heads: int, layerscale: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden, eps=LAYER_NORM_EPS)
        self.attention = Attention(hidden, heads)
        self.layer_scale1 = LayerScale(hidden, layerscale)
        self.norm2 = nn.LayerNorm(hidden, eps=LAYER_NORM_EPS)
        self.mlp = MLP(hidden)
        self.layer_scale2 = LayerScale(hidden, layerscale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.layer_scale1(self.attention(self.norm1(x))) + x
        return self.layer_scale2(self.mlp(self.norm2(x))) + x


class Encoder(nn.Module):
    def __init__(self, hidden: int, heads: int, layers: int, layerscale: float) -> None:
        super().__init__()
        self.layer = nn.ModuleList([Layer(hidden, heads, layerscale) for _ in range(layers)])


class DinoVit(nn.Module):
    """ViT of DINOv2: ``forward(pixel_values)`` -> the normed tokens ``(B, 1 + R + N, D)``
    (CLS, R registers, N patches in row-major order)."""

    def __init__(self, hidden: int, layers: int, heads: int, patch: int, registers: int,
                 pos_grid: int, layerscale: float = 1.0) -> None:
        super().__init__()
        self.embeddings = Embeddings(hidden, patch, pos_grid, registers)
        self.encoder = Encoder(hidden, heads, layers, layerscale)
        self.layernorm = nn.LayerNorm(hidden, eps=LAYER_NORM_EPS)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        x = self.embeddings(pixel_values)
        for layer in self.encoder.layer:
            x = layer(x)
        out: torch.Tensor = self.layernorm(x)
        return out


def random_init(model: DinoVit, layerscale: float, std: float = INIT_STD) -> None:
    """transformers' ``post_init`` of a freshly built DINOv2, draw for draw (module doc): the
    blocks first (their encoder initialises itself when built), then the embeddings."""
    with torch.no_grad():
        for layer in model.encoder.layer:
            assert isinstance(layer, Layer)
            att, mlp = layer.attention, layer.mlp
            for lin in (att.q_proj, att.k_proj, att.v_proj, att.o_proj, mlp.fc1, mlp.fc2):
                nn.init.normal_(lin.weight, mean=0.0, std=std)  # the base class's init, then
                nn.init.trunc_normal_(lin.weight, mean=0.0, std=std)  # DINOv2's, over it
                nn.init.zeros_(lin.bias)
            for ls in (layer.layer_scale1, layer.layer_scale2):
                nn.init.constant_(ls.lambda1, layerscale)
        emb = model.embeddings
        conv = emb.patch_embeddings.projection
        nn.init.normal_(conv.weight, mean=0.0, std=std)
        nn.init.trunc_normal_(conv.weight, mean=0.0, std=std)
        assert conv.bias is not None
        nn.init.zeros_(conv.bias)
        nn.init.trunc_normal_(emb.position_embeddings, mean=0.0, std=std)
        nn.init.trunc_normal_(emb.cls_token, mean=0.0, std=std)
        if emb.registers:
            nn.init.zeros_(emb.register_tokens)
