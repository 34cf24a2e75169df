"""LatentPolicy: encoder + planner + executor, what Stage II pretrains with memory off and Stage III starts from.

    L_latent = lambda_h L_plan + lambda_l L_exec + lambda_b L_bd (Eq. app_latent_loss; the terms in
               ``himem.models.latent_loss``, shared with Stage III's L_ft), c^m = 0 and x~ = x
             [+ lambda_sub L_sub, the subgoal head's positions at the next gripper events (``himem.models.subgoal``)]

Its state dict (encoder.*, planner.*, executor.*[, subgoal.*]) is what Stage III loads by submodule name.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from himem import constants as C
from himem.errors import ConfigError, DataError
from himem.models.action_decoder import masked_mean
from himem.models.encoder import ObservationEncoder
from himem.models.executor import Executor
from himem.models.latent_loss import latent_losses, latent_targets
from himem.models.planner import build_planner
from himem.models.subgoal import SubgoalHead, batch_targets


class LatentPolicy(nn.Module):
    """encoder + planner + executor, pretrained with L_latent (Eq. app_latent_loss) and memory off.

    batch: a WindowDataset window of L = W + K - 1 steps with sources LATENT_L, BOUNDARY, LATENT_H.
    The first W steps are decision steps t; the executor's target at t is Z^l_{t:t+K-1} (chunk_targets).
    """

    def __init__(self, cfg, proprio_dim: int, latent_dim: int | None = None, skill_dim: int | None = None):
        super().__init__()

        self.pcfg = cfg.policy
        self.K = cfg.data.chunk
        d = cfg.policy.hidden_dim
        d_l = latent_dim or cfg.tokenizer.latent_dim
        d_h = skill_dim or cfg.skills.skill_dim
        V, S_ = len(cfg.data.cameras), cfg.data.image_size
        self.encoder = ObservationEncoder(cfg.policy, V, proprio_dim, S_)
        self.planner = build_planner(cfg.policy, state_dim=d, skill_dim=d_h, proprio_dim=proprio_dim, cameras=V, image_size=S_)
        self.executor = Executor(cfg.policy, state_dim=d, skill_dim=d_h, latent_dim=d_l, chunk=self.K)
        self.scfg = cfg.subgoal
        self.subgoal = None  # L_sub on Stage II's windows (policy.lambda_sub); Stage III starts from these weights
        if cfg.policy.lambda_sub > 0:
            if cfg.subgoal.events < 1:
                raise ConfigError(f"policy.lambda_sub={cfg.policy.lambda_sub} needs subgoal.events >= 1 (which events "
                                  "to predict); set subgoal.events=2 or policy.lambda_sub=0")
            self.subgoal = SubgoalHead(d, cfg.subgoal.events, len(cfg.subgoal.position_dims), cfg.memory.gate_hidden)

    def forward(self, batch: dict) -> tuple[Tensor, dict]:
        for k in (C.LATENT_L, C.LATENT_H, C.BOUNDARY):
            if k not in batch:
                raise DataError(f"LatentPolicy: batch lacks {k!r}; build the WindowDataset with sources LatentSource and "
                                "SkillLabelSource (as himem.stages.stage2.policy_dataset does)")
        images, proprio = batch[C.OBS_IMAGES], batch[C.OBS_PROPRIO]  # (B, L, V, 3, H, W), (B, L, P)
        L = images.shape[1]
        W = L - self.K + 1  # decision steps with a full K-window of targets in this sample
        if W < 1:
            raise DataError(f"LatentPolicy: window of {L} steps is shorter than chunk K={self.K}; set policy.window >= data.chunk")
        inside = batch[C.IN_EPISODE_MASK].bool()  # (B, L)
        instr = list(batch[C.OBS_INSTRUCTION])
        # padded steps skip the conv encoder (their outputs are masked out of every loss)
        readout = batch.get(C.OBS_SPATIAL_READOUT)  # the frozen pixel query's cached readout (stage2.pretrain), if any
        if readout is not None:
            if not self.pcfg.ground_freeze:
                raise DataError("LatentPolicy: the batch carries a cached pixel-query readout but policy.ground_freeze=false "
                                "(the pixel query's attention trains); build the dataset without it")
            readout = readout[:, :W]  # (B, W, V, Q*5)
        x, tokens = self.encoder(images[:, :W], proprio[:, :W], instr, return_tokens=True, mask=inside[:, :W],
                                 spatial_readout=readout)  # (B, W, D), (B, W, N, D)
        c_m = torch.zeros_like(x)  # memory disabled in Stage II: c^m = 0, x~ = x
        obs = {C.OBS_TOKENS: tokens, C.OBS_IMAGES: images[:, :W], C.OBS_PROPRIO: proprio[:, :W], C.OBS_INSTRUCTION: instr}
        plan = self.planner(x, c_m, obs)  # z_h (B, W, D_h), b_logit (B, W)

        tg = latent_targets(batch, self.K)  # the first W steps' targets (himem.models.latent_loss)
        z_in = plan.z_h if self.pcfg.executor_input == "predicted" else tg.zh
        zl_hat = self.executor(x, z_in)  # (B, W, K, D_l)
        lat = latent_losses(plan.z_h, plan.b_logit, zl_hat, tg, self.pcfg.boundary_pos_weight)
        p = self.pcfg
        loss = p.lambda_h * lat.plan + p.lambda_l * lat.exec + p.lambda_b * lat.bd
        extra = {}
        if self.subgoal is not None:  # positions at the next J gripper events inside the window (models/subgoal.py)
            sub_t, sub_m = batch_targets(batch, self.scfg, W, inside)  # (B, W, J, P), (B, W, J)
            l_sub = masked_mean(((self.subgoal(x) - sub_t) ** 2).mean(-1), sub_m)
            loss = loss + p.lambda_sub * l_sub
            extra["subgoal"] = float(l_sub.detach())
        with torch.no_grad():
            acc = masked_mean(((plan.b_logit > 0).float() == tg.b).float(), tg.b_mask)
        return loss, {"plan": float(lat.plan.detach()), "exec": float(lat.exec.detach()), "bd": float(lat.bd.detach()),
                      "bd_acc": float(acc), "loss": float(loss.detach())} | extra
