"""Observation encoder x_t = E_theta(o_t, p_t, l), shared by planner, executor and memory (paper Sec. Method).

Per step, no mixing over time: every view goes through one ConvEncoder (shared weights) plus a
learned view embedding e_v; proprioception through a small MLP; the instruction through the
TextEncoder (once per sequence, broadcast over T). The tokens [view_1..view_V, proprio, instruction]
are fused by a linear layer on their concatenation into x_t (B, T, D). ``return_tokens=True`` also
gives the tokens (B, T, N, D), which the small planner may attend to (policy.planner_obs_tokens).

With ``policy.spatial_queries = Q > 0`` every view also gets a *spatial token*: Q queries, each a
linear function of the instruction embedding plus a learned offset, attend over the positions of an
intermediate feature map of that view (``policy.spatial_stage``); each query returns the attended
feature and the soft-argmax (x, y) of its attention, and a linear layer maps the Q readouts to one
token. The tokens are then [view_1..view_V, spatial_1..spatial_V, proprio, instruction] (N = 2V + 2).
This is the small encoder's way to answer "where is the thing the instruction names": a flattened map
has to learn every (colour, position) conjunction before the fusion MLP can look one up, while a
query that matches the named colour at every position finds it directly (grounding probe, with the
text LayerNorm in both: held-out accuracy 0.92 with the query vs 0.89 without after 40 epochs; with
only the colour word kept, 0.91 vs 0.62 after 20 epochs; docs/stage3.md). The paper's VLM planner does this with its own image-text attention.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from himem.data.transforms import frames_to_tensor
from himem.errors import ConfigError, DataError
from himem.models.text import TextEncoder
from himem.models.vision import ConvEncoder


@dataclass
class EncoderOutput:
    x: Tensor  # (B, T, D) fused state x_t
    tokens: Tensor  # (B, T, N, D) the tokens fused into x_t
    spatial_map: Tensor | None  # (B, T, V, C, h, w) the policy.spatial_stage feature map of every view (None: no frames given)


class SpatialQuery(nn.Module):
    """fmap (N, C, h, w), cond (N, D) -> token (N, D) [, attention (N, Q, h*w)]."""

    def __init__(self, channels: int, dim: int, queries: int):
        super().__init__()
        self.queries, self.dim = queries, dim
        self.key = nn.Conv2d(channels, dim, 1)  # per-position key
        self.query = nn.Linear(dim, queries * dim)  # instruction-dependent part of each query
        self.offset = nn.Parameter(torch.zeros(queries, dim))  # instruction-free part (finds what is never named)
        nn.init.normal_(self.offset, std=0.02)
        self.out = nn.Sequential(nn.Linear(queries * (channels + 2), dim), nn.LayerNorm(dim))

    def forward(self, fmap: Tensor, cond: Tensor, return_attention: bool = False):
        N, _, h, w = fmap.shape
        k = self.key(fmap).flatten(2)  # (N, D, h*w)
        q = self.query(cond).reshape(N, self.queries, self.dim) + self.offset  # (N, Q, D)
        att = torch.einsum("nqd,ndp->nqp", q, k).mul(self.dim**-0.5).softmax(-1)  # (N, Q, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=fmap.device), torch.linspace(-1, 1, w, device=fmap.device),
                                indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], -1).to(fmap.dtype)  # (h*w, 2)
        feat = torch.einsum("nqp,ncp->nqc", att, fmap.flatten(2))  # (N, Q, C) attended feature
        xy = att @ grid  # (N, Q, 2) soft-argmax position in [-1, 1]
        tok = self.out(torch.cat([feat, xy], -1).flatten(1))  # (N, D)
        return (tok, att) if return_attention else tok


class PixelQuery(nn.Module):
    """Instruction- (or memory-) queried attention over the *pixels* of a view: images (N, 3, H, W), cond (N, D) -> (N, D).

    The key of a pixel is a 1x1 conv of its RGB, so a query is a direction in colour space: "the blue block" is one
    linear map from the instruction to a colour, found at every position at once, instead of a (colour, position)
    conjunction learned from deep features. A learned per-view, per-query position bias lets a query ignore a fixed
    distractor (the suite's red status lamp) or look at a fixed place (a cue's pedestal); a learned temperature lets it
    sharpen onto a few pixels. Each query returns its soft-argmax (x, y) and the attended RGB. N = M * V with the view
    index fastest (``images.flatten(0, 2)`` of (B, T, V, ...)). On a grounding probe (regress the first grasp's xy
    from the first frame) this query learns where the named block is within a few epochs, where the stage-map query
    and the plain encoder stay at the mean (docs/stage3.md "Colour-keyed pixel attention").

    ``palette=K`` keys a pixel by the nearest of K palette colours instead (``init_palette``: a k-means of the data's
    distinct colours in a chromaticity + brightness space, ``palette_features``, then fixed; a lookup table makes the
    key one gather per pixel) and makes a query a distribution over the palette: "blue" is one palette entry (or a few
    shades), not a direction that must also reject yellow and cyan, so it needs fewer layouts to learn than the
    linear key. The palette lives in a chromaticity + brightness space (``palette_features``), in which the
    grounding warmup before Stage II (train/grounding.py) converges reliably with 4 queries.

    ``chain=True`` (palette only): *colour, then place*. Query 0 attends as above; its attended palette distribution
    c (N, K) adds beta_q log c to the palette logits of queries 1.., and where query 0 looked hardest (its attention over
    its maximum) is subtracted, times gamma_q, from their position logits. "The block that looks like the one on the
    pedestal" is then two one-hop queries. ``return_colour=True`` also returns c (query 0's, with or without the chain):
    the grounding warmup's colour target trains it. Without the chain, one query must learn the colour and the place
    at once, and the warmup rarely finds observe_and_pick_up's matching block.
    """

    def __init__(self, dim: int, queries: int, cameras: int, image_size: int, key_dim: int = 16, palette: int = 0,
                 chain: bool = False):
        super().__init__()
        self.queries, self.key_dim, self.cameras = queries, key_dim, cameras
        self.palette_size = int(palette)
        if self.palette_size:
            # palette key: a pixel's key is the nearest of K palette colours (init_palette: a k-means of the data's
            # distinct colours, then fixed; a buffer, so it travels with the checkpoint), a query is a distribution
            # over the palette
            self.register_buffer("palette", torch.rand(self.palette_size, 4))  # (K, 4) in the key space (palette_features)
            self._lut, self._lut_of, self._lut_version = None, None, -1  # nearest-entry lookup table (built on first use)
            self.query = nn.Linear(dim, queries * self.palette_size)  # cond -> palette logits per query
            # chain: queries 1.. add beta_q * log(query 0's attended palette distribution) to their logits (colour, then place)
            self.chain_beta = nn.Parameter(torch.ones(queries - 1)) if chain else None
            # and subtract gamma_q x query 0's attention (peak 1) from their pixel logits: "that colour, somewhere else"
            # (init 4: started at 0 it is learned slightly negative, which draws queries 1.. towards where query 0
            # looked instead of away from it)
            self.chain_inhibit = nn.Parameter(torch.full((queries - 1,), 4.0)) if chain else None
        else:
            if chain:
                raise ConfigError("PixelQuery(chain=True) chains palette distributions: it needs palette >= 1 (policy.spatial_palette)")
            self.chain_beta = self.chain_inhibit = None
            self.key = nn.Conv2d(3, key_dim, 1)  # per-pixel colour key
            self.query = nn.Linear(dim, queries * key_dim)  # cond -> a colour direction per query (its bias: the fixed part)
        self.pos = nn.Parameter(torch.zeros(cameras, queries, image_size * image_size))  # per-view position bias
        self.log_scale = nn.Parameter(torch.tensor(1.0))  # attention temperature
        self.out = nn.Sequential(nn.Linear(queries * 5, dim), nn.SiLU(), nn.Linear(dim, dim), nn.LayerNorm(dim))

    @property
    def readout_dim(self) -> int:
        """Width of ``readout``: (x, y, r, g, b) per query."""
        return self.queries * 5

    def readout(self, images: Tensor, cond: Tensor) -> Tensor:
        """What the attention reads, before the trainable readout MLP ``out``: (N, Q*5), per query its soft-argmax (x, y)
        then its attended RGB. ``forward`` is ``out(readout(...))``; with the attention frozen (policy.ground_freeze) this
        part is fixed per frame and instruction, so Stages II and III compute it once (``artifacts.caches.ReadoutSource``)."""
        return self.forward(images, cond, readout_only=True)

    def forward(self, images: Tensor, cond: Tensor, return_attention: bool = False, return_colour: bool = False,
                readout_only: bool = False):
        N, _, h, w = images.shape
        if N % self.cameras or h * w != self.pos.shape[-1]:
            raise DataError(f"PixelQuery: expected (M*V, 3, H, W) with V={self.cameras} and H*W={self.pos.shape[-1]}, "
                            f"got {tuple(images.shape)}")
        pix = images.flatten(2)  # (N, 3, h*w)
        if self.palette_size:
            near = self.nearest(pix)  # (N, h*w) nearest palette entry of every pixel
            ql = self.query(cond).reshape(N, self.queries, self.palette_size)  # (N, Q, K) palette logits
            scale = 5.0 * self.log_scale.exp()  # 13.6 at init: a pixel of the wanted colour outweighs ~1e5 others
            pos = self.pos.repeat(N // self.cameras, 1, 1)  # (N, Q, h*w)

            def attend(lq: Tensor, p: Tensor) -> Tensor:  # palette logits (N, q, K), position bias (N, q, h*w) -> (N, q, h*w)
                return ((lq.softmax(-1) * scale).gather(2, near[:, None].expand(N, lq.shape[1], h * w)) + p).softmax(-1)

            if self.chain_beta is None:
                att = attend(ql, pos)  # (N, Q, h*w)
            else:  # query 0 finds a colour; the others look for it (and for what the instruction says)
                att0 = attend(ql[:, :1], pos[:, :1])  # (N, 1, h*w)
                colour = self._palette_share(att0[:, 0], near)  # (N, K)
                rest = ql[:, 1:] + self.chain_beta[:, None] * colour.add(1e-3).log()[:, None]  # (N, Q-1, K)
                seen = att0 / att0.amax(-1, keepdim=True)  # (N, 1, h*w), 1 where query 0 looked hardest
                att = torch.cat([att0, attend(rest, pos[:, 1:] - self.chain_inhibit[:, None] * seen)], 1)  # (N, Q, h*w)
        else:
            q = self.query(cond).reshape(N, self.queries, self.key_dim)  # (N, Q, d_k)
            # q . key(pixel) with a 1x1-conv key = (W_k^T q) . rgb + q . b_k: project the query into RGB instead of
            # keying every pixel (same numbers, no (N, d_k, h*w) key map)
            q_rgb = torch.einsum("nqd,dc->nqc", q, self.key.weight[:, :, 0, 0])  # (N, Q, 3)
            logit = torch.einsum("nqc,ncp->nqp", q_rgb, pix) + (q @ self.key.bias)[..., None]  # (N, Q, h*w)
            logit = logit * self.log_scale.exp() + self.pos.repeat(N // self.cameras, 1, 1)
            att = logit.softmax(-1)  # (N, Q, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=images.device), torch.linspace(-1, 1, w, device=images.device),
                                indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], -1).to(images.dtype)  # (h*w, 2)
        xy = att @ grid  # (N, Q, 2) soft-argmax position in [-1, 1]
        rgb = torch.einsum("nqp,ncp->nqc", att, pix)  # (N, Q, 3) attended colour
        if readout_only:
            return torch.cat([xy, rgb], -1).flatten(1)  # (N, Q*5)
        tok = self.out(torch.cat([xy, rgb], -1).flatten(1))  # (N, D)
        if return_colour:  # query 0's attended palette distribution (N, K): the grounding warmup's colour target
            if not self.palette_size:
                raise ConfigError("PixelQuery: return_colour needs a palette (policy.spatial_palette >= 1)")
            colour = self._palette_share(att[:, 0], near)  # (N, K)
            return (tok, att, colour) if return_attention else (tok, colour)
        return (tok, att) if return_attention else tok

    def _palette_share(self, att: Tensor, near: Tensor) -> Tensor:
        """att (N, P) one query's attention, near (N, P) palette entries -> (N, K): its attention mass per palette colour."""
        return att.new_zeros(att.shape[0], self.palette_size).scatter_add_(1, near, att)

    @torch.no_grad()
    def init_palette(self, frames: Tensor, iters: int = 30, levels: int = 15, seed: int = 0) -> Tensor:
        """Set the palette to a k-means, in the key space (``palette_features``), of the *distinct* colours of ``frames``
        (N, 3, H, W) in [0, 1], each quantized to ``levels`` steps per channel: counting distinct colours rather than
        pixels keeps the few pixels of a small block from being outvoted by the table. Farthest-point initialisation,
        so a colour far from all others (a block's) gets its own entry. Deterministic in ``seed``; returns the palette
        (K, 4)."""
        if not self.palette_size:
            raise ConfigError("PixelQuery.init_palette: built without a palette (policy.spatial_palette=0)")
        if frames.ndim != 4 or frames.shape[1] != 3:
            raise DataError(f"PixelQuery.init_palette: expected frames (N, 3, H, W), got {tuple(frames.shape)}")
        colours = torch.unique((frames.permute(0, 2, 3, 1).reshape(-1, 3).float() * levels).round() / levels, dim=0)  # (U, 3)
        K = self.palette_size
        if len(colours) < K:
            raise DataError(f"PixelQuery.init_palette: the frames hold {len(colours)} distinct colours, fewer than "
                            f"policy.spatial_palette={K}; use a smaller palette or more frames")
        x = palette_features(colours)  # (U, 4)
        g = torch.Generator().manual_seed(seed)
        first = int(torch.randint(len(x), (1,), generator=g))
        c, d = [x[first]], (x - x[first]).pow(2).sum(-1)  # farthest-point seeding
        for _ in range(K - 1):
            j = int(d.argmax())
            c.append(x[j])
            d = torch.minimum(d, (x - x[j]).pow(2).sum(-1))
        c = torch.stack(c)  # (K, 4)
        for _ in range(iters):
            a = torch.cdist(x, c).argmin(1)  # (U,)
            for k in range(K):
                if bool((a == k).any()):
                    c[k] = x[a == k].mean(0)
        self.palette.copy_(c)  # bumps the buffer's version: nearest() rebuilds its table
        return c.clone()

    @torch.no_grad()
    def nearest(self, pix: Tensor) -> Tensor:
        """pix (N, 3, P) in [0, 1] -> (N, P) int64: the index of each pixel's nearest palette entry in the key space.

        A lookup table over the 256^3 8-bit colours, one entry per colour (the frames are 8-bit renders; any other
        input is rounded to the nearest 8-bit colour first), filled as colours are first seen: a frame costs one
        gather, and only the few thousand colours a scene shows are ever computed (filling all 16.7M would cost
        seconds in every process that builds an encoder, the first policy step included). An entry is the same
        number whichever batch first fills it (``_nearest_direct`` is row-wise; tested against the whole table)."""
        if self._lut is None or self._lut_of is not self.palette or self._lut_version != self.palette._version:
            self._lut = torch.full((1 << 24,), -1, dtype=torch.int16, device=self.palette.device)  # -1: not computed yet
            self._lut_of, self._lut_version = self.palette, self.palette._version
        q = (pix.clamp(0, 1) * 255 + 0.5).to(torch.int64)  # (N, 3, P)
        code = (q[:, 0] << 16) | (q[:, 1] << 8) | q[:, 2]  # (N, P) colour index r << 16 | g << 8 | b
        near = self._lut[code]  # (N, P)
        miss = near < 0
        if bool(miss.any()):  # colours not seen before: compute them once
            new = torch.unique(code[miss])  # (M,)
            self._lut[new] = self._nearest_direct(_rgb8_at(new)).to(torch.int16)
            near = self._lut[code]
        return near.long()

    def _nearest_direct(self, rgb: Tensor) -> Tensor:
        """rgb (M, 3) -> (M,) nearest palette index: argmin_k ||f - c_k||^2 = argmax_k (2 f . c_k - ||c_k||^2)."""
        c = self.palette.float()  # (K, 4)
        return torch.addmm(-c.pow(2).sum(-1), palette_features(rgb.float()), 2.0 * c.t()).argmax(-1)


def palette_features(rgb: Tensor) -> Tensor:
    """(..., 3) RGB in [0, 1] -> (..., 4): chromaticity rgb / (r + g + b + 0.15) and 0.3 x brightness (r + g + b) / 3.

    The palette key's space. A face of a block in shadow and one in light differ mostly in brightness, so chromaticity
    keeps a block's shades in one palette entry, while the small brightness term still tells the greys (table, bin,
    robot) apart. In RGB, a k-means over the suite's frames merges orange with yellow, and an "orange" query then
    finds the yellow block."""
    s = rgb.sum(-1, keepdim=True)
    return torch.cat([rgb / (s + 0.15), 0.3 * s / 3], -1)


def _rgb8_at(code: Tensor) -> Tensor:
    """Colour indices r << 16 | g << 8 | b (M,) -> the colours (M, 3) as floats in [0, 1]."""
    return torch.stack([(code >> 16) & 255, (code >> 8) & 255, code & 255], -1).float() / 255


class ObservationEncoder(nn.Module):
    def __init__(self, policy_cfg, cameras: int, proprio_dim: int, image_size: int):
        super().__init__()
        d = policy_cfg.hidden_dim
        self.cameras, self.proprio_dim, self.image_size, self.dim = cameras, proprio_dim, image_size, d
        self.vision = ConvEncoder(3, list(policy_cfg.image_widths), d, image_size)
        self.view_emb = nn.Parameter(torch.zeros(cameras, d))
        nn.init.normal_(self.view_emb, std=0.02)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, d), nn.SiLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.text = TextEncoder(d, kind=policy_cfg.text_kind)
        self.spatial_stage = int(policy_cfg.spatial_stage)
        self.spatial_source = policy_cfg.spatial_source
        self.spatial = None  # the instruction-queried readout (pixels: PixelQuery; stage: SpatialQuery)
        self.spatial_stage_query = None  # spatial_source=both: the stage-map readout beside the pixel one
        if policy_cfg.spatial_queries > 0 and self.spatial_source in ("pixels", "both"):
            self.spatial = PixelQuery(d, policy_cfg.spatial_queries, cameras, image_size,
                                      palette=policy_cfg.spatial_palette,
                                      chain=policy_cfg.spatial_chain)
            if self.spatial_source == "both":
                self.spatial_stage_query = SpatialQuery(self.vision.stage_channels(self.spatial_stage), d, policy_cfg.spatial_queries)
        elif policy_cfg.spatial_queries > 0:
            self.spatial = SpatialQuery(self.vision.stage_channels(self.spatial_stage), d, policy_cfg.spatial_queries)
        self.fuse = nn.Sequential(nn.Linear(self.num_tokens * d, d), nn.SiLU(), nn.Linear(d, d), nn.LayerNorm(d))
        # policy.ground_freeze: the grounding warmup's parameters stay as it left them (train/grounding.py unfreezes them
        # for the warmup itself); set at construction, so Stage III's copy of the encoder is frozen the same way
        self.grounding_frozen = bool(policy_cfg.ground_freeze)
        if self.grounding_frozen:
            for prm in self.grounding_parameters():
                prm.requires_grad_(False)

    def grounding_parameters(self) -> list[nn.Parameter]:
        """What policy.ground_freeze keeps fixed: the text encoder and the pixel query's attention (not its readout MLP)."""
        if not isinstance(self.spatial, PixelQuery):
            raise ConfigError("policy.ground_freeze freezes the pixel query: set policy.spatial_source=pixels (or both)")
        sp = self.spatial
        own = [sp.query, sp.pos, sp.log_scale, sp.chain_beta, sp.chain_inhibit, getattr(sp, "key", None)]  # key: linear only
        params = list(self.text.parameters())
        for m in own:
            if isinstance(m, nn.Parameter):
                params.append(m)
            elif isinstance(m, nn.Module):
                params += list(m.parameters())
        return params

    @property
    def num_tokens(self) -> int:
        readouts = (self.spatial is not None) + (self.spatial_stage_query is not None)
        return (1 + readouts) * self.cameras + 2

    def forward(self, images: Tensor | None, proprio: Tensor, instructions: list[str], return_tokens: bool = False,
                mask: Tensor | None = None, stem: Tensor | None = None, spatial_readout: Tensor | None = None):
        """images (B, T, V, 3, H, W) in [0, 1], proprio (B, T, P), instructions len B -> x (B, T, D) [, tokens (B, T, N, D)]."""
        out = self.encode(images, proprio, instructions, mask=mask, stem=stem, spatial_readout=spatial_readout)
        return (out.x, out.tokens) if return_tokens else out.x

    def encode(self, images: Tensor | None, proprio: Tensor, instructions: list[str], mask: Tensor | None = None,
               stem: Tensor | None = None, spatial_readout: Tensor | None = None) -> EncoderOutput:
        """Everything the encoder computes: x (B, T, D), tokens (B, T, N, D), the spatial-stage map (B, T, V, C, h, w).

        ``mask`` (B, T) bool, optional: the steps that lie inside the episode. The frames of the other (padded) steps
        skip the ConvEncoder and the spatial query, whose outputs there are zeros; every step is encoded on its own,
        so the outputs at the masked-in steps are exactly those of the unmasked call (tested). Whole-episode batches
        are padded to their longest episode, so this saves the padded share of the conv work (~15% in the cpu
        quickstart's Stage III).

        ``stem`` (B, T, V, C, h, w), optional: the ConvEncoder's map after its first n stages (``vision.stem(frames, n)``,
        cached while those stages are frozen: finetune.freeze_conv_stages); the conv then runs from stage n on. The
        frames are still read by the pixel query.

        ``spatial_readout`` (B, T, V, Q*5), optional: the pixel query's ``readout`` of every frame (cached while its
        attention is frozen: policy.ground_freeze); only its readout MLP runs. With both a stem and a readout nothing
        reads the frames: ``images`` may be None, and the output's ``spatial_map`` is then None too.
        """
        if images is None:
            if stem is None or (self.spatial is not None and spatial_readout is None) or self.spatial_stage_query is not None \
                    or self.spatial_source != "pixels":
                raise DataError("ObservationEncoder: images=None needs every frame-reading part cached: a conv stem (stem=) "
                                "and, with a pixel query, its readout (spatial_readout=); pass the frames")
            B, T = stem.shape[:2]
        elif images.ndim != 6 or images.shape[2] != self.cameras:
            raise DataError(f"ObservationEncoder: images must be (B, T, V={self.cameras}, 3, H, W), got {tuple(images.shape)}; "
                            "data.cameras must list the views the policy was built with")
        else:
            B, T = images.shape[:2]
        if spatial_readout is not None:
            if not isinstance(self.spatial, PixelQuery) or self.spatial_source != "pixels":
                raise DataError("ObservationEncoder: spatial_readout is the pixel query's cached readout, but this encoder "
                                f"has {type(self.spatial).__name__ if self.spatial is not None else 'no spatial query'} "
                                "(policy.spatial_source=pixels makes one)")
            if spatial_readout.shape != (B, T, self.cameras, self.spatial.readout_dim):
                raise DataError(f"ObservationEncoder: spatial_readout must be (B={B}, T={T}, V={self.cameras}, "
                                f"Q*5={self.spatial.readout_dim}), got {tuple(spatial_readout.shape)}; rebuild the cache "
                                "with this policy config")
        if proprio.shape[:2] != (B, T) or proprio.shape[-1] != self.proprio_dim:
            raise DataError(f"ObservationEncoder: proprio must be (B={B}, T={T}, P={self.proprio_dim}), got {tuple(proprio.shape)}")
        if len(instructions) != B:
            raise DataError(f"ObservationEncoder: expected {B} instructions (one per sequence), got {len(instructions)}")
        lang = self.text(list(instructions))  # (B, D)
        l = lang[:, None, None].expand(B, T, 1, self.dim)  # (B, T, 1, D)
        frames = None if images is None else images.flatten(0, 2)  # (B*T*V, 3, H, W), the view index fastest
        keep = None  # indices of the frames that are encoded (None: all)
        if mask is not None:
            if mask.shape != (B, T):
                raise DataError(f"ObservationEncoder: mask must be (B={B}, T={T}), got {tuple(mask.shape)}")
            if not bool(mask.all()):
                keep = mask.bool().reshape(B * T, 1).expand(B * T, self.cameras).reshape(-1).nonzero().squeeze(1)  # (n,)
                frames = None if frames is None else frames[keep]  # (n, 3, H, W)

        def scatter(t: Tensor) -> Tensor:  # (n, ...) -> (B*T*V, ...), zeros at the frames not encoded
            return t if keep is None else t.new_zeros((B * T * self.cameras, *t.shape[1:])).index_copy(0, keep, t)

        start, conv_in = 0, frames  # what the ConvEncoder starts from: the frames, or a given stem map
        if stem is not None:
            if stem.ndim != 6 or stem.shape[:3] != (B, T, self.cameras):
                raise DataError(f"ObservationEncoder: stem must be (B={B}, T={T}, V={self.cameras}, C, h, w), got {tuple(stem.shape)}")
            start = self.vision.stem_stages(stem.shape[3:])
            conv_in = stem.flatten(0, 2)
            conv_in = (conv_in if keep is None else conv_in[keep]).float()  # (n, C, h, w)
        if self.spatial_source == "pixels":  # the spatial map is the frame itself
            fmap = frames
            v = self.vision.forward_from(conv_in, start)  # (n, D)
        else:
            v, fmap = self.vision.forward_with_map(conv_in, self.spatial_stage, start=start)  # (n, D), (n, C, h, w)
        parts = []
        if self.spatial is not None:
            cond = lang[:, None].expand(B, T * self.cameras, self.dim).reshape(-1, self.dim)  # (B*T*V, D)
            cond = cond if keep is None else cond[keep]  # (n, D)
            if spatial_readout is not None:  # the frozen attention's cached readout: only the readout MLP runs
                ro = spatial_readout.flatten(0, 2).float()  # (B*T*V, Q*5)
                tok = self.spatial.out(ro if keep is None else ro[keep])  # (n, D)
            else:
                tok = self.spatial(frames if self.spatial_source == "both" else fmap, cond)  # both: the pixel query reads the frame
            parts = [scatter(tok).reshape(B, T, self.cameras, self.dim) + self.view_emb]  # (B, T, V, D)
            if self.spatial_stage_query is not None:  # and the stage-map query the conv features
                parts.append(scatter(self.spatial_stage_query(fmap, cond)).reshape(B, T, self.cameras, self.dim) + self.view_emb)
        if self.spatial_source == "pixels":
            fmap = None if images is None else images.flatten(0, 2)
        else:
            fmap = scatter(fmap)
        v = scatter(v).reshape(B, T, self.cameras, self.dim) + self.view_emb  # (B, T, V, D)
        p = self.proprio(proprio.float())[:, :, None]  # (B, T, 1, D)
        tokens = torch.cat([v, *parts, p, l], dim=2)  # (B, T, N, D)
        x = self.fuse(tokens.flatten(2))  # (B, T, D)
        spatial_map = None if fmap is None else fmap.reshape(B, T, self.cameras, *fmap.shape[1:])
        return EncoderOutput(x=x, tokens=tokens, spatial_map=spatial_map)


def init_palette_from_store(encoder: ObservationEncoder, store, cameras, image_size: int, episodes, frames_per_episode: int = 4,
                            seed: int = 0, max_episodes: int = 160) -> Tensor | None:
    """If the encoder keys pixels by a palette (policy.spatial_palette > 0), set it from the frames of ``episodes``
    (``frames_per_episode`` evenly spaced frames of every view of each, from at most ``max_episodes`` evenly spaced
    episodes: a read decompresses a whole episode, ~40 ms each, and 160 episodes x 4 frames x the views hold the
    store's colours); deterministic. Returns the palette or None."""
    q = getattr(encoder, "spatial", None)
    if not isinstance(q, PixelQuery) or not q.palette_size:
        return None
    import numpy as np

    episodes = list(episodes)
    if len(episodes) > max_episodes:  # evenly spaced, so every task of a multi-task store is in the sample
        episodes = [episodes[k] for k in np.linspace(0, len(episodes) - 1, max_episodes).round().astype(int)]
    frames = []
    for i in episodes:
        e = store.read_episode(i, cameras=list(cameras))
        for c in cameras:
            im = np.asarray(e.images[c])  # (T, H, W, 3)
            frames.append(frames_to_tensor(im[np.linspace(0, len(im) - 1, frames_per_episode).round().astype(int)], image_size))
    if not frames:
        raise DataError("init_palette_from_store: no episodes to take the palette's colours from")
    return q.init_palette(torch.cat(frames), seed=seed)
