"""The Qwen3-VL planner on a tiny Qwen3VLConfig model + a tokenizer built here (no download), loaded through
the same ``from_pretrained(local_dir)`` path the 4B model takes; forward and backward on CPU."""

from __future__ import annotations

import dataclasses

import pytest
import torch

transformers = pytest.importorskip("transformers")

from himem import constants as C
from himem.config import get_preset
from himem.models.planner import build_planner

torch.set_num_threads(1)

WORDS = ["pick", "up", "the", "red", "cube", "open", "drawer", "and", "place", "it"]


def _tiny_qwen_dir(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers

    specials = ["<pad>", "<unk>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
    vocab = {t: i for i, t in enumerate(specials + WORDS)}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = transformers.PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>")
    cfg = transformers.Qwen3VLConfig(
        text_config={"vocab_size": len(vocab), "hidden_size": 128, "intermediate_size": 256, "num_hidden_layers": 2,
                     "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 32,
                     "rope_parameters": {"rope_type": "default", "rope_theta": 5e5, "mrope_section": [8, 4, 4], "mrope_interleaved": True}},
        vision_config={"depth": 2, "hidden_size": 64, "intermediate_size": 128, "num_heads": 4, "patch_size": 16, "spatial_merge_size": 2,
                       "temporal_patch_size": 2, "out_hidden_size": 128, "deepstack_visual_indexes": [0], "num_position_embeddings": 64},
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
    )
    torch.manual_seed(0)
    model = transformers.Qwen3VLForConditionalGeneration(cfg)
    d = tmp_path / "tiny-qwen3-vl"
    model.save_pretrained(d)
    fast.save_pretrained(d)
    return d


@pytest.mark.parametrize("lora", [4, 0])
def test_tiny_qwen_planner_forward_backward(tmp_path, lora):
    d = _tiny_qwen_dir(tmp_path)
    cfg = get_preset("tiny")
    pol = dataclasses.replace(cfg.policy, planner="qwen", qwen_path=str(d), qwen_dtype="float32", qwen_image_size=32,
                              qwen_lora_rank=lora, qwen_gradient_checkpointing=False)
    B, T, V, D, D_h, P = 2, 2, 2, pol.hidden_dim, 16, 4
    planner = build_planner(pol, state_dim=D, skill_dim=D_h, proprio_dim=P, cameras=V, image_size=32)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, T, D, generator=g, requires_grad=True)
    obs = {C.OBS_IMAGES: torch.rand(B, T, V, 3, 32, 32, generator=g), C.OBS_PROPRIO: torch.randn(B, T, P, generator=g),
           C.OBS_INSTRUCTION: ["pick up the red cube", "open the drawer"]}
    out = planner(x, torch.zeros(B, T, D), obs)
    assert out.z_h.shape == (B, T, D_h) and out.b_logit.shape == (B, T)
    assert torch.isfinite(out.z_h).all()
    (out.z_h.pow(2).mean() + out.b_logit.mean()).backward()
    assert x.grad is not None and x.grad.abs().sum() > 0  # soft token P_x(x~) reaches the readout
    assert planner.proj_p.weight.grad.abs().sum() > 0 and planner.head_z[1].weight.grad.abs().sum() > 0
    named = dict(planner.backbone.named_parameters())
    if lora:
        lora_grads = [p.grad for n, p in named.items() if "lora_" in n]
        assert lora_grads and any(gr is not None and gr.abs().sum() > 0 for gr in lora_grads)
        assert all(p.grad is None for n, p in named.items() if "lora_" not in n)  # base weights frozen
    else:
        assert any(p.grad is not None for n, p in named.items() if "visual" in n)  # whole backbone trains
    # the images matter (the vision tower is wired in), per step
    obs2 = dict(obs)
    im = obs[C.OBS_IMAGES].clone()
    im[0, 1] = 1 - im[0, 1]
    obs2[C.OBS_IMAGES] = im
    with torch.no_grad():
        a, b = planner(x, torch.zeros(B, T, D), obs).z_h, planner(x, torch.zeros(B, T, D), obs2).z_h
    changed = (a - b).abs().sum(-1) > 1e-6
    assert changed.tolist() == [[False, True], [False, False]]


def test_patchify_matches_qwen_layout():
    """Our torch patchify against the reference reshape of Qwen2-VL's image processor (numpy)."""
    import numpy as np

    from himem.models.planner_qwen import patchify

    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, 64, 64, generator=g)
    mean = std = torch.full((3,), 0.5)
    pix, grid = patchify(img, 16, 2, 2, mean, std)
    x = ((img.numpy() - 0.5) / 0.5)
    patches = np.tile(x, (2, 1, 1, 1))  # (tp, C, H, W)
    gh = gw = 4
    p = patches.reshape(1, 2, 3, gh // 2, 2, 16, gw // 2, 2, 16).transpose(0, 3, 6, 4, 7, 2, 1, 5, 8)
    ref = p.reshape(gh * gw, 3 * 2 * 16 * 16)
    assert grid == (1, 4, 4) and np.allclose(pix.numpy(), ref, atol=1e-6)
