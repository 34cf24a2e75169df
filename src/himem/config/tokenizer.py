"""Stage I tokenizer section: the variational latent-action tokenizer q_phi(z^l | c_t) and its losses.

Loss (Eq. low_latent_loss, with Eq. app_action_mask for the alignment term)::

    L_l = flow_weight * L1(D_flow(z, o_t), pool(Phi_t))  +  lambda_a * L_align  +  beta * KL(q || N(0, I))

- L1 is the mean absolute error over views, both components and the decode grid, averaged over the
  valid transitions of the batch; the target is the cached normalized flow area-averaged to
  ``decode_size`` x ``decode_size`` (decoding at a reduced resolution keeps the decoder cheap on CPU).
- L_align = sum_t I_t ||D_align(z_t, o_t, p_t) - a_t||^2 / sum_t I_t over labelled transitions
  (0, not NaN, when a batch has none); actions are in normalized units.
- KL is summed over the latent dimensions and averaged over valid transitions.
Normalized flow is small (a few hundredths of the frame per step), so beta is small too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from himem.config.base import check

FUSIONS = ("attn", "concat", "mean")
TEXT_KINDS = ("hash", "minilm")


@dataclass
class TokenizerConfig:
    latent_dim: int = 16  # D_l: size of z^l
    hidden_dim: int = 128  # width of per-view features (m^(v), s^(v)), the fused context and the heads
    vis_widths: list[int] = field(default_factory=lambda: [32, 64, 64])  # E_vis ConvEncoder stage widths (each halves the frame)
    flow_widths: list[int] = field(default_factory=lambda: [32, 64])  # E_flow ConvEncoder stage widths (on the cached flow grid)
    dec_widths: list[int] = field(default_factory=lambda: [32, 64])  # D_flow's own o_t encoder stage widths; the last one is also D_flow's conv width
    dec_blocks: int = 3  # D_flow: residual 3x3 conv blocks at decode_size, each FiLM-conditioned on [z, e_v]
    decode_size: int = 16  # D_flow output grid (decode_size^2 per view); the target flow is area-averaged to it
    fusion: str = "attn"  # Fuse_mot / Fuse_sem across views: attn (1 self-attention layer + mean) | concat | mean
    use_next_frame: bool = True  # the posterior also sees E_vis(o_{t+1}) (c_t contains o_{t+1}); D_flow never does
    text_kind: str = "hash"  # instruction features: hash (trainable n-gram bag) | minilm (frozen MiniLM, extra text)
    text_buckets: int = 4096  # hash buckets of the n-gram text encoder
    flow_input_scale: float = 20.0  # normalized flow is multiplied by this before E_flow (and D_flow predicts in these units)
    flow_weight: float = 1.0  # weight of the flow L1 term (1 in Eq. low_latent_loss)
    lambda_a: float = 0.1  # lambda_a: weight of the masked action-alignment term
    beta: float = 1e-4  # beta: weight of the KL term
    logvar_min: float = -10.0  # clamp of the posterior log-variance (numerical safety)
    logvar_max: float = 4.0

    def __post_init__(self):
        check(self.latent_dim >= 1, "tokenizer.latent_dim", f"expected >= 1, got {self.latent_dim}")
        check(self.hidden_dim >= 4, "tokenizer.hidden_dim", f"expected >= 4, got {self.hidden_dim}")
        for name in ("vis_widths", "flow_widths", "dec_widths"):
            w = getattr(self, name)
            check(len(w) >= 1 and all(int(x) >= 1 for x in w), f"tokenizer.{name}", f"expected a non-empty list of positive ints, got {w}")
        check(self.dec_blocks >= 1, "tokenizer.dec_blocks", f"expected >= 1, got {self.dec_blocks}")
        check(self.decode_size >= 2, "tokenizer.decode_size", f"expected >= 2, got {self.decode_size}")
        check(self.fusion in FUSIONS, "tokenizer.fusion", f"expected one of {FUSIONS}, got {self.fusion!r}")
        check(self.fusion != "attn" or self.hidden_dim % 4 == 0, "tokenizer.hidden_dim", f"fusion=attn uses 4 heads: hidden_dim must be a multiple of 4, got {self.hidden_dim}")
        check(self.text_kind in TEXT_KINDS, "tokenizer.text_kind", f"expected one of {TEXT_KINDS}, got {self.text_kind!r}")
        check(self.text_buckets >= 1, "tokenizer.text_buckets", f"expected >= 1, got {self.text_buckets}")
        check(self.flow_input_scale > 0, "tokenizer.flow_input_scale", f"expected > 0, got {self.flow_input_scale}")
        check(self.flow_weight >= 0, "tokenizer.flow_weight", f"expected >= 0, got {self.flow_weight}")
        check(self.lambda_a >= 0, "tokenizer.lambda_a", f"expected >= 0, got {self.lambda_a}")
        check(self.beta >= 0, "tokenizer.beta", f"expected >= 0, got {self.beta}")
        check(self.logvar_min < self.logvar_max, "tokenizer.logvar_min", f"expected logvar_min < logvar_max, got {self.logvar_min} >= {self.logvar_max}")


PRESETS = {
    # tiny: 32 px frames, 16 px flow, 8 x 8 decode; trains in seconds
    "tiny": TokenizerConfig(latent_dim=8, hidden_dim=32, vis_widths=[8, 16], flow_widths=[8, 16], dec_widths=[8, 16], dec_blocks=2, decode_size=8),
    # cpu: 64 px frames, 32 px flow, 16 x 16 decode; a few minutes on 2 cores
    "cpu": TokenizerConfig(latent_dim=16, hidden_dim=64, vis_widths=[16, 32, 32], flow_widths=[16, 32], dec_widths=[16, 32], dec_blocks=3, decode_size=16),
    # paper: 224 px frames, DPFlow stored at 64 px, larger encoders, 32-d latents
    "paper": TokenizerConfig(latent_dim=32, hidden_dim=256, vis_widths=[32, 64, 128, 256], flow_widths=[32, 64, 128], dec_widths=[64, 128, 128], dec_blocks=4, decode_size=32),
}
