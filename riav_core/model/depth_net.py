"""One RIAV-MVS depth pass (`depth.*` in the official state dict), split at the point where the pose enters.

`encode` runs everything that depends only on the images (F-Net, fusion, reference attention, C-Net, context
convs); `refine` builds the cost volume for given relative poses and iterates the index field. The authors
re-run the whole pass after correcting the poses; splitting it lets the second pass reuse the encoding, which is
where most of the time goes, without changing a single number of the result.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from riav_core.model.attention import AttentionAggregator, ReferenceSelfAttention, asymmetric_attention
from riav_core.model.config import ModelConfig
from riav_core.model.context_net import ContextEncoder
from riav_core.model.cost_volume import MatchingPyramid, plane_sweep_correlation
from riav_core.model.depth_head import ProbabilityHead, convex_upsample, depth_confidence, regress_depth, sample_bins
from riav_core.model.feature_net import FeatureFusion, FeatureShrinker, MnasNetFeatures, imagenet_normalize
from riav_core.model.update_block import UpdateBlock

UPSAMPLE = 4  # the cost volume, GRU and index field live at 1/4 of the input resolution


@dataclass
class ViewEncoding:
    """Everything a depth pass needs that does not depend on the poses."""

    ref_feature: torch.Tensor                 # [B,C,h,w] fused (+ attention) reference feature at 1/4
    src_features: torch.Tensor                # [B,V,C,h,w]
    hidden: list[torch.Tensor]                # initial GRU states at 1/4, 1/8, 1/16, [B,128,·,·]
    context: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]  # (cz, cr, cq) per level
    debug: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class DepthPass:
    """Outputs of one depth pass. Index units: coarse bins at 1/4 (θ), fine bins at full resolution (θ↑)."""

    depth: torch.Tensor                       # [B,1,H,W] metres, after the last iteration
    depth_iters: list[torch.Tensor]           # [initial] + one per iteration where computed
    index_iters: list[torch.Tensor]           # θ₀, θ₁, …, θ_T at 1/4
    index_up: torch.Tensor                    # θ↑ after the last iteration [B,1,H,W]
    softargmin_depth: torch.Tensor            # [B,1,h,w] Σ softmax(C)·bins (a training target)
    cost_volume: torch.Tensor                 # [B,D,h,w]
    confidence_raw: torch.Tensor | None = None
    index_up_iters: list[torch.Tensor] = field(default_factory=list)


class DepthNet(nn.Module):
    """The depth module of RIAV-MVS with the official submodule names."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        #: Queries per attention block: bounds peak memory at query_block × HW × heads floats.
        self.attention_query_block = 1024
        #: How the cost volume is computed (riav_core.model.cost_volume.FORMS); the ONNX export traces "onnxruntime".
        self.correlation_form = "auto"
        hidden = config.hidden_dim
        self.feature_extractor = MnasNetFeatures()
        self.feature_shrinker = FeatureShrinker()
        # The 128->32 fusion exists in every released variant; only the 32-channel (base) model uses it.
        self.feature_fusion = FeatureFusion(128, 32)
        self.cnet = ContextEncoder(hidden)
        corr_channels = config.corr_levels * (2 * config.corr_radius + 1)
        self.update_block = UpdateBlock(hidden, corr_channels, UPSAMPLE)
        self.context_zqr_convs = nn.ModuleList(nn.Conv2d(hidden, hidden * 3, 3, padding=1) for _ in range(3))
        self.prob_net = ProbabilityHead(hidden, config.num_fine_bins, UPSAMPLE)
        if config.use_attention:
            self.spf = FeatureFusion(128, 128)
            self.f1_att = ReferenceSelfAttention(128, config.attention_heads, 128, config.attention_max_pos)
            self.f1_aggregator = AttentionAggregator(128, config.attention_heads, 128)

    # ----------------------------------------------------------------------------------------------------------
    def matching_features(self, images: torch.Tensor) -> torch.Tensor:
        """[N,3,H,W] in [0,1] -> fused matching feature [N,C,H/4,W/4]."""
        half, quarter, eighth, sixteenth = self.feature_shrinker(self.feature_extractor(imagenet_normalize(images)))
        fusion = self.spf if self.config.use_attention else self.feature_fusion
        return fusion(half, quarter, eighth, sixteenth)

    def view_features(self, images: torch.Tensor,
                      debug: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """images [B,N,3,H,W] -> (reference feature [B,C,h,w] with attention, source features [B,N-1,C,h,w]).

        All views go through F-Net as one batch. At inference that is only faster; in training it also makes
        BatchNorm normalise reference and sources with the same statistics, which matching needs: with batch 1,
        separate calls would give the reference its own statistics and the dot products a view-dependent bias.
        """
        b, n = images.shape[:2]
        features = self.matching_features(images.flatten(0, 1))
        features = features.view(b, n, *features.shape[1:])
        ref, src = features[:, 0], features[:, 1:]
        if debug is not None:
            debug["fused_ref"] = ref
        if self.config.use_attention:
            ref = asymmetric_attention(ref, self.f1_att, self.f1_aggregator, self.attention_query_block)
            if debug is not None:
                debug["ref_feat_attn"] = ref
        return ref, src

    def encode(self, images: torch.Tensor, keep_debug: bool = False) -> ViewEncoding:
        """images [B,N,3,H,W] (index 0 = reference) -> pose-independent encoding."""
        debug: dict[str, torch.Tensor] = {}
        ref, src = self.view_features(images, debug if keep_debug else None)
        heads = self.cnet(images[:, 0])
        hidden = [torch.tanh(h) for h, _ in heads]
        context = [tuple(conv(F.relu(c)).split(self.config.hidden_dim, dim=1))
                   for (_, c), conv in zip(heads, self.context_zqr_convs)]
        return ViewEncoding(ref, src, hidden, context, debug)

    # ----------------------------------------------------------------------------------------------------------
    def initial_index(self, volume: torch.Tensor, bins: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """θ₀ [B,1,h,w] (soft-argmin over planes, or plane 0) and the soft-argmin depth [B,1,h,w]."""
        prob = torch.softmax(volume, dim=1)
        softargmin_depth = (prob * bins.view(1, -1, 1, 1)).sum(1, keepdim=True)
        if self.config.softargmin_init:
            planes = torch.arange(bins.numel(), dtype=volume.dtype, device=volume.device).view(1, -1, 1, 1)
            index = (prob * planes).sum(1, keepdim=True).clamp(0, bins.numel() - 1)
        else:
            index = torch.zeros_like(softargmin_depth)
        return index, softargmin_depth

    def refine(self, encoding: ViewEncoding, T: torch.Tensor, K_quarter: torch.Tensor, bins: torch.Tensor,
               fine_bins: torch.Tensor, iters: int, all_iterations: bool = False,
               with_confidence: bool = False) -> DepthPass:
        """Cost volume for poses T [B,V,4,4] (ref→src), then `iters` GRU updates of the index field.

        `all_iterations` upsamples and regresses depth after every iteration (training, per-iteration output);
        otherwise only after the last one, as the authors' eval forward does.
        """
        cfg = self.config
        volume = plane_sweep_correlation(encoding.ref_feature, encoding.src_features, T, K_quarter, bins,
                                         cfg.correlation_scale, form=self.correlation_form)
        pyramid = MatchingPyramid(volume, cfg.corr_levels, cfg.corr_radius)
        index, softargmin_depth = self.initial_index(volume, bins)
        initial = F.interpolate(_coarse_depth(bins, index), scale_factor=UPSAMPLE, mode="bilinear",
                                align_corners=True)
        depth_iters, index_iters, index_up_iters = [initial.detach()], [index], []
        hidden = list(encoding.hidden)
        depth = index_up = planes = None
        for step in range(1, iters + 1):
            index = index.detach()
            corr = pyramid.lookup(index)
            hidden, delta = self.update_block(hidden, encoding.context, corr, index)
            index = index + delta
            index_iters.append(index)
            if all_iterations or step == iters:
                index_up = convex_upsample(index, self.update_block.upsample_mask(hidden[0]), UPSAMPLE)
                planes = self.prob_net(hidden[0])
                depth = regress_depth(planes, index_up, fine_bins, cfg.prob_radius)
                depth_iters.append(depth)
                index_up_iters.append(index_up)
        confidence = depth_confidence(planes, index_up.detach()) if with_confidence and planes is not None else None
        return DepthPass(depth, depth_iters, index_iters, index_up, softargmin_depth, volume,
                         confidence, index_up_iters)


def _coarse_depth(bins: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Coarse planes read linearly at θ₀ (the iteration-0 depth), clipped to the bin range."""
    return sample_bins(bins, index).clamp(bins[0], bins[-1])
