"""Finetune section: Stage III's loss weights (Eqs. app_ft_loss, app_gate_loss), initialisation, freezing and caching.

L_ft = L_act + alpha_h L_plan + alpha_l L_exec + alpha_b L_bd + alpha_m L_gate (+ subgoal_weight L_sub with
``subgoal.events`` > 0). The memory mechanics are the ``memory`` section, the decoder the ``decoder`` section.
"""

from __future__ import annotations

from dataclasses import dataclass

from himem.config.base import check


@dataclass
class FinetuneConfig:
    # ---- loss weights (Eq. app_ft_loss, app_gate_loss) ---------------------------------------------------------
    chunk_discount: float = 1.0  # L_act weight of chunk position k is chunk_discount^k (1 = the paper's uniform mean).
    # < 1 spends the decoder on the actions that are executed first (inference.n_action_steps=1) rather than on
    # far-future actions, which noisy demonstrations make unpredictable (measured on a BC probe: docs/stage3.md)
    alpha_h: float = 0.1  # alpha_h: weight of L_plan (skill latent MSE, auxiliary)
    alpha_l: float = 0.1  # alpha_l: weight of L_exec (latent chunk MSE, auxiliary)
    alpha_b: float = 0.1  # alpha_b: weight of L_bd (boundary-head BCE, auxiliary)
    alpha_m: float = 0.1  # alpha_m: weight of L_gate
    lambda_r: float = 0.01  # lambda_r: L1 sparsity on the read gate alpha^r inside L_gate
    lambda_w: float = 0.01  # lambda_w: L1 sparsity on the write gate alpha^w inside L_gate
    gate_pos_weight: float = 4.0  # BCE weight of boundary steps in L_gate (boundaries are ~1 in 10-20 steps; a missed
    #                               write loses an event, an extra one costs a slot); 1.0 = the paper's plain BCE
    subgoal_weight: float = 1.0  # weight of L_sub (masked MSE in normalized proprio units; subgoal.events > 0) in L_ft
    # ---- initialisation, freezing, caching ---------------------------------------------------------------------
    init_from_stage2: bool = True  # initialise encoder/planner/executor from RUN/stage2 when it exists
    freeze_encoder: bool = False  # keep the (Stage II) encoder E_theta frozen in Stage III; the paper fine-tunes it
    cache_features: bool = True  # run what is frozen once per frame before training instead of at every step: with
    #                              freeze_encoder and the small planner the whole x_t (and tokens), without loading images
    #                              (10-50x cheaper steps); else the frozen conv stages (freeze_conv_stages) and, with
    #                              policy.ground_freeze, the pixel query's attention readout (also in Stage II's
    #                              pretraining). The passes give the numbers the live encoder gives. false = all live
    freeze_conv_stages: int = 0  # Stage III keeps the first this many stride-2 stages of the encoder's ConvEncoder at their
    #                              Stage II weights (no gradient, so no backward through them); the later stages, the
    #                              projection and the rest of E_theta still fine-tune. 0 = fine-tune all (the paper)

    def __post_init__(self):
        check(0.0 < self.chunk_discount <= 1.0, "finetune.chunk_discount", f"expected in (0, 1] (1 = uniform), got {self.chunk_discount}")
        for name in ("alpha_h", "alpha_l", "alpha_b", "alpha_m", "lambda_r", "lambda_w", "subgoal_weight"):
            v = getattr(self, name)
            check(v >= 0, f"finetune.{name}", f"loss weights must be >= 0, got {v}")
        check(self.gate_pos_weight > 0, "finetune.gate_pos_weight", f"expected > 0 (1 = plain BCE), got {self.gate_pos_weight}")
        check(self.freeze_conv_stages >= 0, "finetune.freeze_conv_stages",
              f"expected >= 0 (0 = fine-tune every stage), got {self.freeze_conv_stages}")


PRESETS = {
    "tiny": FinetuneConfig(),
    # cpu: the encoder is fine-tuned as in the paper (memory tasks need L_act to shape what the tokens store), all but its
    # first two conv stages (freeze_conv_stages, below). With every stage fine-tuned, a step
    # costs ~0.6 s at 32 px (B=16, whole 27-step episodes) but ~10 s at 64 px with 55-step windows on 2 cores;
    # finetune.freeze_encoder=true (frozen, cached Stage II encoder) brings that to ~0.25-0.8 s.
    # chunk_discount=0.2: the executed first actions dominate L_act (noisy demonstrations; docs/stage3.md)
    # freeze_conv_stages=2: the first two conv stages (80% of the encoder's multiply-adds at 32 px) keep their Stage II
    # weights and run once per frame before training (artifacts.caches.StemSource), which cuts a Stage III step to about a third
    # teacher-forced and about half after the warmup, with the later stages still fine-tuned for what the memory
    # stores (docs/stage3.md "Where the cpu and quickstart settings come from")
    "cpu": FinetuneConfig(chunk_discount=0.2, freeze_conv_stages=2),
    "paper": FinetuneConfig(),
}
