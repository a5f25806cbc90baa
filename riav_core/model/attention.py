"""Asymmetric self-attention on the reference feature (paper §3.2): only the reference view is attended.

Logits are GMA-style content + relative-position terms, q·k + q·E_h[u−x] + q·E_w[v−y], 4 heads of 128 dims;
the aggregated value is projected and added back through a learnable gate γ (initialised to 0).

The authors materialise the full [B, heads, HW, HW] attention (4 × 5120² floats ≈ 420 MB at 320×256). Here the
queries are processed in row blocks, so peak memory is bounded by `query_block` × HW per head; the result is
the same softmax, only evaluated piecewise.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RelativePositionEmbedding(nn.Module):
    """Embedding tables indexed by the row offset (u − x) and column offset (v − y), each offset + max_pos − 1."""

    def __init__(self, max_pos: int = 160, dim: int = 128):
        super().__init__()
        self.max_pos = max_pos
        self.rel_height = nn.Embedding(2 * max_pos - 1, dim)
        self.rel_width = nn.Embedding(2 * max_pos - 1, dim)
        offsets = torch.arange(max_pos).view(1, -1) - torch.arange(max_pos).view(-1, 1)
        self.register_buffer("rel_ind", offsets + max_pos - 1)  # persistent: part of the official state dict

    def index_table(self, size: int) -> torch.Tensor:
        """[size, size] offset indices; beyond max_pos the table is resized bilinearly and truncated (as upstream)."""
        if size <= self.max_pos:
            return self.rel_ind[:size, :size]
        resized = F.interpolate(self.rel_ind[None, None].float(), size=(size, size), mode="bilinear",
                                align_corners=True)
        return resized[0, 0].long().clamp(0, 2 * self.max_pos - 2)

    def forward(self, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns E_h [H(query row x), H(key row u), d] and E_w [W(query col y), W(key col v), d]."""
        return self.rel_height(self.index_table(height)), self.rel_width(self.index_table(width))


class ReferenceSelfAttention(nn.Module):
    """Attention weights over the reference feature map (`depth.f1_att`)."""

    def __init__(self, dim: int = 128, heads: int = 4, dim_head: int = 128, max_pos: int = 160):
        super().__init__()
        self.heads, self.dim_head = heads, dim_head
        self.scale = dim_head ** -0.5
        self.to_qk = nn.Conv2d(dim, heads * dim_head * 2, 1, bias=False)
        self.pos_emb = RelativePositionEmbedding(max_pos, dim_head)

    def queries_keys(self, fmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q (scaled), k: [B, heads, H, W, d]."""
        b, _, h, w = fmap.shape
        q, k = self.to_qk(fmap).chunk(2, dim=1)
        q, k = (t.view(b, self.heads, self.dim_head, h, w).permute(0, 1, 3, 4, 2) for t in (q, k))
        return q * self.scale, k


class AttentionAggregator(nn.Module):
    """f + γ · W_proj(attn · W_v f) (`depth.f1_aggregator`)."""

    def __init__(self, dim: int = 128, heads: int = 4, dim_head: int = 128):
        super().__init__()
        self.heads = heads
        self.scale_factor = nn.Parameter(torch.zeros(1))
        self.value_conv = nn.Conv2d(dim, heads * dim_head, 1, bias=False)
        self.projection_layer = nn.Conv2d(heads * dim_head, dim, 1, bias=False)


def asymmetric_attention(fmap: torch.Tensor, weights: ReferenceSelfAttention, aggregator: AttentionAggregator,
                         query_block: int = 1024) -> torch.Tensor:
    """Attention-augmented reference feature f + γ·proj(softmax(logits)·v), [B,C,H,W] -> [B,C,H,W].

    Kept as a function of the two official submodules (`f1_att`, `f1_aggregator`) so their state-dict names stay
    where released checkpoints expect them.
    """
    b, _, h, w = fmap.shape
    q, k = weights.queries_keys(fmap)                                   # [B,n,H,W,d]
    emb_h, emb_w = weights.pos_emb(h, w)                                # [H,H,d], [W,W,d]
    # Position logits separate into a row term (depends on x, y, u) and a column term (x, y, v).
    pos_rows = torch.einsum("bnxyd,xud->bnxyu", q, emb_h)              # [B,n,H,W,H]
    pos_cols = torch.einsum("bnxyd,yvd->bnxyv", q, emb_w)              # [B,n,H,W,W]
    heads, hw = weights.heads, h * w
    q = q.reshape(b, heads, hw, -1)
    k_t = k.reshape(b, heads, hw, -1).transpose(-1, -2)                 # [B,n,d,HW]
    pos_rows = pos_rows.reshape(b, heads, hw, h, 1)
    pos_cols = pos_cols.reshape(b, heads, hw, 1, w)
    v = aggregator.value_conv(fmap).view(b, heads, -1, hw).transpose(-1, -2)  # [B,n,HW,d]
    blocks = []
    for start in range(0, hw, query_block):
        rows = slice(start, start + query_block)
        logits = (q[:, :, rows] @ k_t).view(b, heads, -1, h, w)
        logits += pos_rows[:, :, rows]  # in place: each block's logits are 4·block·HW floats, allocated once
        logits += pos_cols[:, :, rows]
        blocks.append(logits.view(b, heads, -1, hw).softmax(dim=-1) @ v)
    out = torch.cat(blocks, 2).transpose(-1, -2).reshape(b, -1, h, w)   # channel = head·d + d'
    return fmap + aggregator.scale_factor * aggregator.projection_layer(out)
