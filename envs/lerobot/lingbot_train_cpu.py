"""``lerobot-train`` for LingBot-VA on the CPU: LeRobot's own trainer, with FlexAttention's CPU backward let through.

Runs in the LeRobot peer environment with the LingBot-VA extra (``make env-lerobot-lingbot``), with the arguments
``lerobot-train`` takes::

    .venv-lerobot/bin/python envs/lerobot/lingbot_train_cpu.py --policy.type=lingbot_va --policy.attn_mode=flex ...

Why: LeRobot trains LingBot-VA only with ``attn_mode='flex'`` (``training_loss_from_streams`` raises otherwise: the
block-causal flow-matching masks are FlexAttention block masks), and torch 2.11's ``flex_attention`` refuses inputs
that need a gradient on the CPU (``_validate_device``: "FlexAttention does not support backward on CPU"), so plain
``lerobot-train`` stops at the first training step on this machine. The check guards the compiled kernels; the eager
reference implementation (``sdpa_dense`` forward and backward, the full score matrix with the mask applied) computes
the same attention and its gradient on any device. So this script, before it hands over to
``lerobot.scripts.lerobot_train.main``:

- lets ``_validate_device`` pass CPU inputs (other devices keep torch's check);
- gives LeRobot's ``FlexAttnFunc`` the eager ``flex_attention`` and ``create_block_mask`` (its own ``_ensure_compiled``
  would ``torch.compile`` both, and inductor has no CPU backward for FlexAttention either); the masks are LeRobot's.

Nothing else changes: the policy, its loss, the optimizer and the checkpoint are LeRobot's. The eager path
materialises a (tokens x tokens) score matrix per head, which is fine at a reduced size and is not how LingBot-VA is
meant to train (on CUDA, plain ``lerobot-train`` with the compiled kernels). Serving needs none of this: inference
runs with ``attn_mode='torch'`` (SDPA).
"""

from __future__ import annotations

import sys


def allow_flex_attention_backward_on_cpu() -> None:
    import torch.nn.attention.flex_attention as fa
    from lerobot.policies.lingbot_va.utils import FlexAttnFunc

    torch_check = fa._validate_device

    def validate_device(query, key, value):
        if query.device.type != "cpu":
            torch_check(query, key, value)

    fa._validate_device = validate_device
    FlexAttnFunc.flex_attn = staticmethod(fa.flex_attention)
    # LeRobot calls it with _compile=True; eager builds the same mask without inductor.
    FlexAttnFunc.compiled_create_block_mask = staticmethod(
        lambda *args, _compile=False, **kwargs: fa.create_block_mask(*args, _compile=False, **kwargs))


def main() -> int:
    allow_flex_attention_backward_on_cpu()
    from lerobot.scripts.lerobot_train import main as lerobot_train

    sys.argv[0] = "lerobot-train"
    return lerobot_train() or 0


if __name__ == "__main__":
    sys.exit(main())
