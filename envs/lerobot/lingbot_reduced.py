"""LeRobot's LingBot-VA at a reduced size: random-init frozen modules for ``--policy.wan_pretrained_path``, and the
default configuration's sizes.

Runs in the LeRobot peer environment with the LingBot-VA extra (``make env-lerobot-lingbot``)::

    .venv-lerobot/bin/python envs/lerobot/lingbot_reduced.py --out runs/lingbot/wan     # builds DIR/{vae,text_encoder,tokenizer}
    .venv-lerobot/bin/python envs/lerobot/lingbot_reduced.py --default-sizes            # counts the real thing, allocates nothing

LingBot-VA (``lerobot.policies.lingbot_va``) trains only its Wan2.2 dual-stream transformer; it loads three frozen
modules from ``config.wan_pretrained_path`` with ``from_pretrained(path, subfolder=...)``: a Wan2.2 VAE
(``AutoencoderKLWan``, ``vae/``), a UMT5-XXL text encoder (``UMT5EncoderModel``, ``text_encoder/``) and its T5
tokenizer (``T5TokenizerFast``, ``tokenizer/``), about 20 GB that only the hub has. ``--out`` writes modules of the
same classes, randomly initialised from ``--seed``, at the sizes the policy's code fixes and otherwise small:

- the VAE keeps what the policy relies on: ``z_dim`` 48 (the transformer's ``in_channels``; ``_infer`` draws 48-channel
  latents), 4x temporal downsampling (``observation_delta_indices`` takes ``4 * frame_chunk_size`` frames for
  ``frame_chunk_size`` latent frames), 16x spatial (patch 2 x three 2x stages; ``_latent_hw`` is ``height // 16``) and
  Wan2.2's residual blocks; ``--vae-base-dim`` and ``--vae-res-blocks`` make it small. Its ``latents_mean`` and
  ``latents_std`` are 0 and 1: they normalise a random encoder's output, so Wan2.2's figures would mean nothing;
- the text encoder's ``d_model`` is ``--text-dim``, which must be the transformer's ``--policy.text_dim``;
- the tokenizer is a T5 (Unigram) tokenizer over the printable ASCII characters and the words of ``--words``, with
  T5's special tokens (``<pad>`` 0, ``</s>`` 1, ``<unk>`` 2) and no sentinels; the encoder's vocabulary is its size.

Random frozen modules are not LingBot-VA's pretrained ones: a policy trained on them shows that the path runs and
what it costs, not how LingBot-VA does. ``--default-sizes`` builds the default transformer (30 layers, 24 heads x 128,
ffn 14336), Wan2.2's VAE and UMT5-XXL's encoder on the ``meta`` device and prints their parameters and bytes.
"""

from __future__ import annotations

import argparse
import json
import string
import sys
from pathlib import Path
from typing import Any

# What the policy's code fixes (lerobot/policies/lingbot_va): the latent channels, the VAE's strides, the prompt length.
Z_DIM = 48
VAE_PATCH = 2  # AutoencoderKLWan patchifies 2x2 pixels into 12 input channels before the encoder
TEMPORAL_DOWNSAMPLE = [False, True, True]  # two 2x time stages: 4x
DIM_MULT = [1, 2, 4, 4]  # three 2x space stages, times the patch: 16x
# Wan2.2's VAE (Wan-AI/Wan2.2-TI2V-5B-Diffusers vae/config.json) and UMT5-XXL's encoder (google/umt5-xxl), for the sizes.
WAN22_VAE = {"base_dim": 160, "decoder_base_dim": 256, "num_res_blocks": 2}
UMT5_XXL = {"vocab_size": 256384, "d_model": 4096, "d_ff": 10240, "d_kv": 64, "num_heads": 64, "num_layers": 24}
DEFAULT_WORDS = "pick up the place put on in into a cube block red green blue object target bin drawer open close and"


def vae_config(base_dim: int, decoder_base_dim: int, res_blocks: int) -> dict[str, Any]:
    return {"base_dim": base_dim, "decoder_base_dim": decoder_base_dim, "z_dim": Z_DIM, "dim_mult": DIM_MULT,
            "num_res_blocks": res_blocks, "attn_scales": [], "temperal_downsample": TEMPORAL_DOWNSAMPLE, "dropout": 0.0,
            "latents_mean": [0.0] * Z_DIM, "latents_std": [1.0] * Z_DIM, "is_residual": True,
            "in_channels": 3 * VAE_PATCH**2, "out_channels": 3 * VAE_PATCH**2, "patch_size": VAE_PATCH,
            "scale_factor_temporal": 4, "scale_factor_spatial": 8 * VAE_PATCH}


def umt5_config(vocab_size: int, d_model: int, d_ff: int, d_kv: int, num_heads: int, num_layers: int):
    from transformers import UMT5Config

    return UMT5Config(vocab_size=vocab_size, d_model=d_model, d_ff=d_ff, d_kv=d_kv, num_heads=num_heads,
                      num_layers=num_layers, num_decoder_layers=num_layers, feed_forward_proj="gated-gelu",
                      tie_word_embeddings=False, dropout_rate=0.0, pad_token_id=0, eos_token_id=1, decoder_start_token_id=0)


def build_tokenizer(words: list[str]):
    """A T5 tokenizer (Unigram over '▁'-marked pieces, T5's pre-tokenizer, '</s>' appended): every printable ASCII
    character and, so that a task is a few tokens rather than one a character, each word of ``words``."""
    from transformers import T5TokenizerFast

    pieces = ["▁", *(c for c in string.printable if not c.isspace()), *(f"▁{w}" for w in sorted(set(words)))]
    vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    # Longer pieces score higher, so "▁pick" wins over "▁" + "p" + "i" + "c" + "k".
    vocab += [(p, -10.0 / len(p)) for p in dict.fromkeys(pieces)]
    return T5TokenizerFast(vocab=vocab, extra_ids=0, model_max_length=512)


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


def build(out: Path, text_dim: int, text_layers: int, text_heads: int, vae_base_dim: int, vae_res_blocks: int,
          words: list[str], seed: int) -> dict[str, Any]:
    import torch
    from diffusers import AutoencoderKLWan
    from transformers import UMT5EncoderModel

    if text_dim % text_heads:
        raise SystemExit(f"--text-dim {text_dim}: must be a multiple of --text-heads {text_heads}")
    earlier = all((out / s).is_dir() for s in ("vae", "text_encoder", "tokenizer"))
    if out.exists() and any(out.iterdir()) and not earlier:
        raise SystemExit(f"--out {out}: exists, is not empty and is not an earlier output (no vae/, text_encoder/, "
                         "tokenizer/); pick another --out")
    torch.manual_seed(seed)
    tok = build_tokenizer(words)
    tok.save_pretrained(out / "tokenizer")
    vae = AutoencoderKLWan(**vae_config(vae_base_dim, vae_base_dim, vae_res_blocks))
    vae.save_pretrained(out / "vae")
    cfg = umt5_config(len(tok), text_dim, 2 * text_dim, text_dim // text_heads, text_heads, text_layers)
    enc = UMT5EncoderModel(cfg)
    enc.save_pretrained(out / "text_encoder")
    ids = tok(["pick up the red cube"], return_tensors="pt").input_ids[0].tolist()
    return {"out": str(out.resolve()), "seed": seed,
            "vae": {"class": type(vae).__name__, "params": n_params(vae), "z_dim": Z_DIM, "base_dim": vae_base_dim,
                    "num_res_blocks": vae_res_blocks, "stride": [4, 16, 16]},
            "text_encoder": {"class": type(enc).__name__, "params": n_params(enc), "d_model": text_dim,
                             "num_layers": text_layers, "num_heads": text_heads, "vocab_size": cfg.vocab_size},
            "tokenizer": {"class": type(tok).__name__, "vocab_size": len(tok), "example": {"pick up the red cube": ids}},
            "policy_flags": [f"--policy.wan_pretrained_path={out.resolve()}", f"--policy.text_dim={text_dim}"]}


def default_sizes() -> dict[str, Any]:
    """The default LingBot-VA transformer, Wan2.2's VAE and UMT5-XXL's encoder, built on the meta device (no memory)."""
    import torch
    from diffusers import AutoencoderKLWan
    from lerobot.policies.lingbot_va.configuration_lingbot_va import LingBotVAConfig
    from lerobot.policies.lingbot_va.utils import WanTransformer3DModel
    from transformers import UMT5EncoderModel

    c = LingBotVAConfig()
    keys = ("patch_size", "num_attention_heads", "attention_head_dim", "in_channels", "out_channels", "action_dim",
            "text_dim", "freq_dim", "ffn_dim", "num_layers", "cross_attn_norm", "eps", "rope_max_seq_len")
    with torch.device("meta"):
        tr = WanTransformer3DModel(**{k: getattr(c, k) for k in keys})
        vae = AutoencoderKLWan(**vae_config(WAN22_VAE["base_dim"], WAN22_VAE["decoder_base_dim"], WAN22_VAE["num_res_blocks"]))
        enc = UMT5EncoderModel(umt5_config(**UMT5_XXL))
    p_tr, p_vae, p_enc = n_params(tr), n_params(vae), n_params(enc)
    p_vae_enc = n_params(vae.encoder) + n_params(vae.quant_conv)
    gib = 2**30
    return {
        "transformer": {"config": {k: getattr(c, k) for k in keys}, "params": p_tr, "bf16_GiB": p_tr * 2 / gib,
                        # bf16 weights and gradients, and AdamW's two moments in the parameters' dtype (bf16): 8 B a param
                        "train_state_bf16_adamw_GiB": p_tr * 8 / gib,
                        "train_state_fp32_adamw_GiB": p_tr * 16 / gib},
        "vae": {"config": WAN22_VAE | {"z_dim": Z_DIM}, "params": p_vae, "encoder_params": p_vae_enc, "bf16_GiB": p_vae * 2 / gib},
        "text_encoder": {"config": UMT5_XXL, "params": p_enc, "bf16_GiB": p_enc * 2 / gib},
        "frozen_bf16_GiB": (p_vae + p_enc) * 2 / gib,
        "total_params": p_tr + p_vae + p_enc,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, help="the wan_pretrained_path directory to write (vae/, text_encoder/, tokenizer/)")
    p.add_argument("--default-sizes", action="store_true", help="print the default configuration's sizes instead")
    p.add_argument("--text-dim", type=int, default=32, help="the text encoder's d_model = the policy's --policy.text_dim")
    p.add_argument("--text-layers", type=int, default=1)
    p.add_argument("--text-heads", type=int, default=2)
    p.add_argument("--vae-base-dim", type=int, default=8, help="the VAE's first width (Wan2.2: 160); later stages x2, x4, x4")
    p.add_argument("--vae-res-blocks", type=int, default=1, help="residual blocks a stage (Wan2.2: 2)")
    p.add_argument("--words", default=DEFAULT_WORDS, help="whole-word pieces of the tokenizer (spaces between)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="also write the report here")
    a = p.parse_args(argv)
    if a.default_sizes == (a.out is not None):
        p.error("give --out DIR (build the reduced modules) or --default-sizes (count the default ones), one of them")
    rep = default_sizes() if a.default_sizes else build(a.out, a.text_dim, a.text_layers, a.text_heads, a.vae_base_dim,
                                                        a.vae_res_blocks, a.words.split(), a.seed)
    text = json.dumps(rep, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
