"""HiMem-WAM: encoder -> gated memory -> planner -> executor -> action decoder (Stage III, paper Eq. app_ft_loss).

Per step t (Appendix A.7):

    x_t            = E(o_t, p_t, l)                                  encoder (per step, no mixing over time)
    c^m_t, x~_t    = read(M_t, x_t)                                  memory (0 / x_t when M_t is empty)
    z^h_t, b_t     = planner(x~_t, c^m_t, o_t)
    Z^l_{t:t+K-1}  = executor(x~_t, z^h_t)
    a_{t:t+K-1}    = D_act(Z^l, x~_t)
    alpha^w_t      = sigma(G_w(x~_t, z^h_t, b_t)); write gamma_t to M_{t+1} if alpha^w_t > eta

``forward(batch)`` runs this over a window of W = L - K + 1 decision steps *in parallel*, with the memory
carried across the window. Where the bank starts:

* by default empty at every window start (whole episodes, ``data.window = 0``, or windows that may start anywhere);
* with ``memory.carry_across_windows`` (training only), from the bank the row's previous window of the same episode
  ended with (``WindowCarry``): the Stage III stream batches (``himem.data.sampler.StreamBatches``) give row r of
  every batch the next window of row r's episode, so over an episode the bank is the one deployment builds. The carried
  bank is detached (truncated backprop through the carried state, as Transformer-XL's memory): a window's losses train
  how it reads the tokens written in earlier windows, not how those were written. A row whose window starts at step 0
  starts empty.

* **Teacher-forced warmup** (the first ``memory.teacher_warmup_steps`` optimizer steps, Eq. app_teacher_memory):
  writes happen at b_bar_t = 1 with gamma^teach_t = Gamma(x_t, zbar^h_t, Pool(Z^l_{t:t+K-1})). Nothing written
  depends on memory, so one parallel pass computes the bank of every step exactly (masked attention, see
  ``himem.models.memory``); it equals the step-by-step pass (tested).
* **After warmup** writes are alpha^w_t > eta with gamma_t = Gamma(x~_t, z^h_t, Pool(Z^l_hat)): the flags and the
  tokens of step t depend on the bank at t, i.e. on earlier flags and tokens. We solve this causal recursion by a
  Jacobi fixed-point iteration of the parallel pass (no grad; start from the teacher bank): pass i recomputes all
  flags/tokens from pass i-1's. Step t only reads steps tau < t, so once the first j writes are right they stay
  right, so the iteration reaches the sequential result after at most (number of writes + 1) passes. In practice
  the tokens contract much faster (measured: flags settle in ~3 passes, tokens to 1e-6 in ~6, on 200-step
  episodes with ~100 writes), so we stop when a pass flips no write flag and moves no token by more than
  ``memory.fixed_point_tol``. The encoder runs once; each pass re-runs only memory/planner/executor/gates.
  ``memory.fixed_point_iters`` caps the passes; the metric ``mem/unconverged`` is 1 when the cap was hit (then
  the parallel pass differs from the sequential one by ``mem/fixed_point_residual``). On top of the fixed point,
  ``memory.grad_unroll`` passes run with grad (truncated backprop through memory: gradient reaches the last
  grad_unroll - 1 write levels; >= 2 lets Gamma_psi learn from downstream losses after warmup).
* ``memory.enabled = False`` (the --no-memory ablation): c^m = 0, x~ = x, no bank, no gates, no L_gate.

The warmup step counter comes from the Trainer's ``on_step(step)`` hook (optimizer steps, not micro-batches).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

from himem import constants as C
from himem.data.sampler import chunk_targets
from himem.errors import ConfigError, DataError
from himem.models.action_decoder import ActionDecoder, ActionOutput, masked_mean
from himem.models.encoder import ObservationEncoder
from himem.models.executor import Executor
from himem.models.latent_loss import LatentTargets, latent_losses, latent_targets
from himem.models.memory import GatedMemory, MemorySpatialRead, MemoryState, gate_loss, masked_mean_pool
from himem.models.planner import build_planner
from himem.models.subgoal import SubgoalHead, batch_targets, check_dims, horizon_targets, time_to_go_targets


@dataclass
class ModelSpec:
    """Dimensions not in the config (they come from the store); saved with the weights as a buffer."""

    proprio_dim: int  # P
    action_dim: int  # A
    latent_dim: int  # D_l (cfg.tokenizer.latent_dim)
    skill_dim: int  # D_h (cfg.skills.skill_dim)

    def as_tensor(self) -> Tensor:
        return torch.tensor([getattr(self, f.name) for f in fields(self)], dtype=torch.long)

    @classmethod
    def from_tensor(cls, t: Tensor) -> ModelSpec:
        return cls(*[int(v) for v in t.tolist()])


@dataclass
class PassOutput:
    """One pass over W decision steps (parallel) or the stack of W single steps (sequential)."""

    x: Tensor  # (B, W, D) encoder states
    x_tilde: Tensor  # (B, W, D)
    c_m: Tensor  # (B, W, D)
    alpha_r: Tensor  # (B, W)
    z_h: Tensor  # (B, W, D_h)
    b_logit: Tensor  # (B, W) boundary head (pre-sigmoid)
    z_l: Tensor  # (B, W, K, D_l) predicted latent chunks
    act: ActionOutput | None  # actions (B, W, K, A); None from a pass that only resolves the writes (run_parallel)
    write_logit: Tensor  # (B, W) write gate (pre-sigmoid)
    gamma: Tensor  # (B, W, D_m) candidate tokens gamma_t = Gamma(x~, z^h, Pool(Z^l_hat))
    written: Tensor  # (B, W) bool: the write decision that built the bank read by the *next* steps
    bank_size: Tensor  # (B, W) long: |M_t|
    bank: MemoryState | None = None  # the bank after the last step, M_W (detached), from a pass given an initial bank


def default_submodules(cfg, spec: ModelSpec) -> dict[str, nn.Module]:
    """encoder / planner / executor from the Stage II modules. A replacement (``submodules_fn``) keeps their signatures:

    - ``encoder(images (B, T, V, 3, H, W), proprio (B, T, P), instructions [B], mask=None) -> x (B, T, D)``, per step
      (no mixing over time); ``mask`` (B, T) marks the steps inside the episode and may be ignored;
    - ``planner(x_tilde (B, T, D), c_m (B, T, D), obs) -> .z_h (B, T, D_h), .b_logit (B, T)``;
    - ``executor(x_tilde (B, T, D), z_h (B, T, D_h)) -> Z^l chunk (B, T, K, D_l)``.
    """
    return {
        "encoder": ObservationEncoder(cfg.policy, len(cfg.data.cameras), spec.proprio_dim, cfg.data.image_size),
        "planner": build_planner(cfg.policy, state_dim=cfg.policy.hidden_dim, skill_dim=spec.skill_dim,
                                 proprio_dim=spec.proprio_dim, cameras=len(cfg.data.cameras), image_size=cfg.data.image_size),
        "executor": Executor(cfg.policy, state_dim=cfg.policy.hidden_dim, skill_dim=spec.skill_dim,
                             latent_dim=spec.latent_dim, chunk=cfg.data.chunk),
    }


def _require(batch: dict, key: str, why: str) -> Tensor:
    if key not in batch:
        raise DataError(f"batch: missing key {key!r} ({why}); build the WindowDataset with the Stage I/II sources "
                        f"(LatentSource, SkillLabelSource) as himem.stages.stage3 does")
    return batch[key]


class HiMemWAM(nn.Module):
    def __init__(self, cfg, spec: ModelSpec, submodules: dict[str, nn.Module] | None = None):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        self.mcfg, self.fcfg = cfg.memory, cfg.finetune
        self.chunk = cfg.data.chunk
        d = cfg.policy.hidden_dim
        subs = submodules if submodules is not None else default_submodules(cfg, spec)
        self.encoder, self.planner, self.executor = subs["encoder"], subs["planner"], subs["executor"]
        self.memory = GatedMemory(cfg.memory, d, spec.skill_dim, spec.latent_dim) if cfg.memory.enabled else None
        self.spatial_read = None
        if cfg.memory.enabled and cfg.memory.spatial_read > 0:
            pixels = cfg.policy.spatial_source == "pixels"
            ch = 3 if pixels else self.encoder.vision.stage_channels(cfg.policy.spatial_stage)
            self.spatial_read = MemorySpatialRead(ch, d, cfg.memory.spatial_read, len(cfg.data.cameras),
                                                  pixels_of=cfg.data.image_size if pixels else 0)
        self.action_decoder = ActionDecoder(cfg.decoder, spec.latent_dim, d, spec.action_dim, cfg.data.chunk)
        sg = cfg.subgoal
        if sg.events > 0 or sg.horizons:
            check_dims(sg, spec.action_dim, spec.proprio_dim)  # fail at build time, not at the first batch
        # G(x~_t): positions at the next J gripper events (subgoal.events; models/subgoal.py)
        self.subgoal = SubgoalHead(d, sg.events, len(sg.position_dims), cfg.memory.gate_hidden) if sg.events > 0 else None
        # G_h(x~_t): positions h steps ahead (subgoal.horizons; Stage III only)
        self.subgoal_horizon = (SubgoalHead(d, len(sg.horizons), len(sg.position_dims), cfg.memory.gate_hidden)
                                if sg.horizons else None)
        # G_T(x~_t): log(1 + steps left in the episode) (subgoal.time_to_go; Stage III only)
        self.subgoal_ttg = SubgoalHead(d, 1, 1, cfg.memory.gate_hidden) if sg.time_to_go else None
        self.register_buffer("model_spec", spec.as_tensor())  # persisted: rebuild without the store
        if cfg.finetune.freeze_encoder:
            self.encoder.requires_grad_(False)  # the Trainer optimizes only parameters that require grad
        elif cfg.finetune.freeze_conv_stages:
            vision = getattr(self.encoder, "vision", None)
            if not hasattr(vision, "freeze_stages"):
                raise ConfigError(f"finetune.freeze_conv_stages={cfg.finetune.freeze_conv_stages} freezes stages of the encoder's "
                                  f"ConvEncoder, but {type(self.encoder).__name__} has none (encoder.vision); set it to 0")
            vision.freeze_stages(cfg.finetune.freeze_conv_stages, "finetune.freeze_conv_stages")
        self._step = 0  # optimizer step (Trainer.on_step); < teacher_warmup_steps = teacher-forced memory
        # the bank each batch row carries into its next window (memory.carry_across_windows; None = empty per window)
        self.carry = WindowCarry() if cfg.memory.enabled and cfg.memory.carry_across_windows else None

    # ---- training-step hook -----------------------------------------------------------------------------------
    def on_step(self, step: int) -> None:
        self._step = int(step)

    def train(self, mode: bool = True) -> HiMemWAM:
        super().train(mode)
        if self.fcfg.freeze_encoder:
            self.encoder.eval()
        return self

    @property
    def teacher_forcing(self) -> bool:
        return self._step < self.mcfg.teacher_warmup_steps

    # ---- the bank carried across training windows (memory.carry_across_windows; the Trainer checkpoints it) ------
    def carry_state(self) -> dict[str, Tensor]:
        return {} if self.carry is None else self.carry.state_dict()

    def load_carry_state(self, tensors: dict[str, Tensor]) -> None:
        if self.carry is not None:
            self.carry.load_state_dict(tensors, device=self.model_spec.device)

    # ---- pieces ------------------------------------------------------------------------------------------------
    def _heads(self, x: Tensor, x_tilde: Tensor, c_m: Tensor, alpha_r: Tensor, obs: dict | None,
               bank_size: Tensor, actions: bool = True) -> PassOutput:
        """Planner, executor, decoder and write gate on memory-adapted states (B, T, D).

        ``actions=False`` skips the action decoder (``act`` is None): the write flags and tokens do not depend on it.
        """
        if self.spatial_read is not None:  # x~ = x + alpha^r (W_m c^m + S(map, c^m))
            fmap = _require(obs, C.OBS_SPATIAL_MAP, "the encoder's spatial map for memory.spatial_read")
            x_tilde = x_tilde + alpha_r.unsqueeze(-1) * self.spatial_read(fmap, c_m)
        plan = self.planner(x_tilde, c_m, obs)
        z_h, b_logit = plan.z_h, plan.b_logit  # (B, T, D_h), (B, T)
        z_l = self.executor(x_tilde, z_h)  # (B, T, K, D_l)
        act = self.action_decoder(z_l, x_tilde) if actions else None  # (B, T, K, A)
        if self.memory is not None:
            write_logit = self.memory.write_logit(x_tilde, z_h, torch.sigmoid(b_logit))  # (B, T)
            gamma = self.memory.candidate(x_tilde, z_h, masked_mean_pool(z_l))  # (B, T, D_m)
        else:
            write_logit = torch.full_like(b_logit, -torch.inf)
            gamma = x.new_zeros(*x.shape[:2], 0)
        written = torch.sigmoid(write_logit) > self.mcfg.write_threshold
        return PassOutput(x=x, x_tilde=x_tilde, c_m=c_m, alpha_r=alpha_r, z_h=z_h, b_logit=b_logit, z_l=z_l, act=act,
                          write_logit=write_logit, gamma=gamma, written=written, bank_size=bank_size)

    def _pass(self, x: Tensor, obs: dict | None, bank_gamma: Tensor, bank_written: Tensor, actions: bool = True,
              init: MemoryState | None = None, steps: Tensor | None = None) -> PassOutput:
        """Parallel pass: the bank at t = ``init`` (None: empty) plus bank_gamma at the steps tau < t with bank_written
        (compressed past N_max). ``steps`` (B, T): episode step indices (the write steps memory.time_tag keys)."""
        r = self.memory.read_parallel(x, bank_gamma, bank_written, init, steps=steps)
        out = self._heads(x, r.x_tilde, r.c_m, r.alpha_r, obs, r.bank_size, actions=actions)
        return out

    def _no_memory_pass(self, x: Tensor, obs: dict | None) -> PassOutput:
        zeros = torch.zeros_like(x)
        B, T = x.shape[:2]
        return self._heads(x, x, zeros, x.new_zeros(B, T), obs,
                           torch.zeros(B, T, dtype=torch.long, device=x.device))

    def teacher_tokens(self, x: Tensor, z_h_bar: Tensor, z_l_chunk: Tensor, z_l_mask: Tensor) -> Tensor:
        """gamma^teach = Gamma(x_t, zbar^h_t, Pool(Z^l_{t:t+K-1})) (Eq. app_teacher_token): (B, T, D_m)."""
        return self.memory.candidate(x, z_h_bar, masked_mean_pool(z_l_chunk, z_l_mask))

    # ---- batch -> targets ----------------------------------------------------------------------------------------
    def _targets(self, batch: dict) -> dict[str, Any]:
        K = self.chunk
        if C.OBS_IMAGES not in batch and C.OBS_FEATURES not in batch and C.OBS_CONV_STEM not in batch:
            _require(batch, C.OBS_IMAGES, "camera frames")
        L = batch[C.IN_EPISODE_MASK].shape[1]
        if L < K:
            raise DataError(f"batch: window length {L} < chunk K={K}; use WindowDataset(length=data.window + K - 1)")
        W = L - K + 1
        inside = batch[C.IN_EPISODE_MASK].bool()
        act, act_mask = chunk_targets(batch[C.ACTIONS], batch[C.ACTIONS_MASK].bool() & inside, K)  # (B,W,K,A), (B,W,K)
        _require(batch, C.LATENT_L, "Stage I latents Z^l")
        _require(batch, C.LATENT_H, "unfolded skill targets")
        _require(batch, C.BOUNDARY, "unfolded boundary labels")
        lat = latent_targets(batch, K)  # zh, zl, b (B, W, ...) and their masks, as Stage II's (himem.models.latent_loss)
        step = inside[:, :W]  # (B, W) decision step inside the episode
        sub = {}
        if self.subgoal is not None:  # positions at the next J gripper events after t (models/subgoal.py)
            _require(batch, C.OBS_PROPRIO, "proprio (the subgoal targets' positions)")
            sub_t, sub_m = batch_targets(batch, self.cfg.subgoal, W, inside)  # (B, W, J, P), (B, W, J)
            sub = {"sub": sub_t, "sub_mask": sub_m}
        if self.subgoal_horizon is not None:  # positions h steps after t (models/subgoal.py)
            _require(batch, C.OBS_PROPRIO, "proprio (the subgoal targets' positions)")
            pos = batch[C.OBS_PROPRIO][..., self.cfg.subgoal.position_dims].float()
            hor_t, hor_m = horizon_targets(pos, inside, W, self.cfg.subgoal.horizons)  # (B, W, H, P), (B, W, H)
            sub |= {"sub_h": hor_t, "sub_h_mask": hor_m}
        if self.subgoal_ttg is not None:  # steps left in the episode (models/subgoal.py)
            ttg_t, ttg_m = time_to_go_targets(_require(batch, C.TIMESTEP, "step indices (the time-to-go targets)"),
                                              _require(batch, C.EPISODE_LENGTH, "episode lengths (the time-to-go targets)"),
                                              inside, W)  # (B, W), (B, W)
            sub |= {"ttg": ttg_t[..., None, None], "ttg_mask": ttg_m[..., None]}  # (B, W, 1, 1), (B, W, 1): a head's shapes
        return sub | vars(lat) | {
            "W": W,
            "obs": {k: batch[k][:, :W] for k in (C.OBS_IMAGES, C.OBS_PROPRIO, C.OBS_FEATURES, C.OBS_FEATURE_TOKENS, C.OBS_CONV_STEM,
                                                 C.OBS_SPATIAL_READOUT)
                    if k in batch}
            | {C.OBS_INSTRUCTION: batch[C.OBS_INSTRUCTION]},
            "step": step,
            "timestep": batch[C.TIMESTEP][:, :W] if C.TIMESTEP in batch else torch.arange(W, device=step.device).expand_as(step),
            "act": act, "act_mask": act_mask,
        }

    def encode(self, obs: dict, mask: Tensor | None = None) -> Tensor:
        """x = E(o, p, l): (B, T, D). With policy.planner_obs_tokens the encoder tokens are added to obs for the planner.

        Cached features (obs[C.OBS_FEATURES], frozen encoder only) are used as they are. ``mask`` (B, T): the steps inside
        the episode; padded steps skip the conv encoder (ObservationEncoder.encode), nothing at a real step changes.
        """
        if C.OBS_FEATURES in obs:
            if not self.fcfg.freeze_encoder:
                raise DataError("batch carries cached encoder features but finetune.freeze_encoder=false; the encoder would "
                                "not be trained: set finetune.freeze_encoder=true or finetune.cache_features=false")
            if self.cfg.policy.planner_obs_tokens:
                obs[C.OBS_TOKENS] = _require(obs, C.OBS_FEATURE_TOKENS, "cached encoder tokens for planner_obs_tokens")
            if self.spatial_read is not None and C.OBS_SPATIAL_MAP not in obs:
                raise DataError("memory.spatial_read reads the encoder's feature maps, which cached features do not keep: "
                                "set finetune.cache_features=false (or memory.spatial_read=0)")
            return obs[C.OBS_FEATURES]
        if self.fcfg.freeze_encoder:
            with torch.no_grad():
                return self._encode(obs, mask)
        return self._encode(obs, mask)

    def _encode(self, obs: dict, mask: Tensor | None = None) -> Tensor:
        want_tokens = self.cfg.policy.planner_obs_tokens
        stem = obs.get(C.OBS_CONV_STEM)  # cached output of the frozen conv stages (artifacts.caches.StemSource), if any
        if stem is not None:
            frozen = self.fcfg.freeze_conv_stages
            if not frozen or self.encoder.vision.stem_stages(stem.shape[3:]) != frozen:
                raise DataError(f"batch carries a cached conv stem of shape {tuple(stem.shape[3:])} but finetune.freeze_conv_stages="
                                f"{frozen}: the stem must be the output of exactly the frozen stages (rebuild the cache, or set "
                                "finetune.cache_features=false)")
        kw = {} if stem is None else {"stem": stem}  # (an encoder without a ConvEncoder never gets one)
        if C.OBS_SPATIAL_READOUT in obs:  # the frozen pixel query's cached readout (artifacts.caches.ReadoutSource)
            if not self.cfg.policy.ground_freeze:
                raise DataError("batch carries a cached pixel-query readout but policy.ground_freeze=false: the pixel query's "
                                "attention trains, so its readout changes at every step; set finetune.cache_features=false "
                                "or policy.ground_freeze=true")
            kw["spatial_readout"] = obs[C.OBS_SPATIAL_READOUT]
        images = obs.get(C.OBS_IMAGES)  # None: every part that reads frames is cached (stem and readout)
        if images is None and self.spatial_read is not None:
            raise DataError("memory.spatial_read reads the frames, which this batch does not carry: build the dataset with "
                            "load_images=True (stage3 keeps them when memory.spatial_read > 0)")
        if want_tokens or self.spatial_read is not None:
            enc = self.encoder.encode(images, obs[C.OBS_PROPRIO], list(obs[C.OBS_INSTRUCTION]), mask=mask, **kw)
            if want_tokens:
                obs[C.OBS_TOKENS] = enc.tokens  # (B, T, N, D)
            if self.spatial_read is not None:
                obs[C.OBS_SPATIAL_MAP] = enc.spatial_map  # (B, T, V, C, h, w)
            return enc.x
        return self.encoder(images, obs[C.OBS_PROPRIO], list(obs[C.OBS_INSTRUCTION]), mask=mask, **kw)  # (B, T, D)

    # ---- parallel training pass ---------------------------------------------------------------------------------
    def run_parallel(self, batch: dict, teacher: bool | None = None,
                     init: MemoryState | None = None) -> tuple[PassOutput, dict, dict[str, Tensor]]:
        """All W decision steps of a window batch at once: (PassOutput (B, W, ...), targets, stats).

        ``init``: the bank at the window start, per row (``WindowCarry``); None = empty. With it the output's ``bank`` is
        the bank after the window's last step (detached), the start of the row's next window.
        """
        tg = self._targets(batch)
        teacher = self.teacher_forcing if teacher is None else teacher
        x = self.encode(tg["obs"], mask=tg["step"])  # (B, W, D); padded steps skip the conv encoder
        stats: dict[str, Tensor] = {}
        if self.memory is None:
            return self._no_memory_pass(x, tg["obs"]), tg, stats
        t_written = (tg["b"] > 0.5) & tg["b_mask"]  # (B, W) writes at b_bar_t = 1 (Eq. app_teacher_memory)
        t_gamma = self.teacher_tokens(x, tg["zh"], tg["zl"], tg["zl_mask"])  # (B, W, D_m)
        if teacher:
            out = self._pass(x, tg["obs"], t_gamma, t_written, init=init, steps=tg["timestep"])
            out.written = t_written
            if init is not None:
                out.bank = self.memory.state_after(t_gamma, t_written, tg["timestep"], init)
            return out, tg, stats
        # after warmup: Jacobi fixed point of (flags, tokens), then grad_unroll passes with grad
        gamma, written = t_gamma.detach(), t_written
        iters, converged, residual = 0, False, float("inf")
        with torch.no_grad():
            xd = x.detach()
            for iters in range(1, self.mcfg.fixed_point_iters + 1):
                o = self._pass(xd, tg["obs"], gamma, written, actions=False, init=init, steps=tg["timestep"])  # flags and tokens only
                new_written = o.written & tg["step"]
                flips = int((new_written != written).sum())
                residual = float((o.gamma - gamma).abs().max()) if gamma.numel() else 0.0
                converged = flips == 0 and residual <= self.mcfg.fixed_point_tol
                gamma, written = o.gamma, new_written
                if converged:
                    break
        out = None
        for k in range(self.mcfg.grad_unroll):  # only the last pass's actions enter the loss: the others skip the decoder
            last = k == self.mcfg.grad_unroll - 1
            out = self._pass(x, tg["obs"], gamma, written, actions=last, init=init, steps=tg["timestep"])
            out.written = out.written & tg["step"]
            gamma, written = out.gamma, out.written
        if init is not None:  # the flags and tokens of the last pass build the bank the next window starts from
            out.bank = self.memory.state_after(gamma, written, tg["timestep"], init)
        stats["mem/fixed_point_iters"] = torch.tensor(float(iters))
        stats["mem/unconverged"] = torch.tensor(0.0 if converged or self.mcfg.fixed_point_iters == 0 else 1.0)
        stats["mem/fixed_point_residual"] = torch.tensor(residual if self.mcfg.fixed_point_iters else 0.0)
        return out, tg, stats

    def loss(self, out: PassOutput, tg: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """L_ft = L_act + alpha_h L_plan + alpha_l L_exec + alpha_b L_bd + alpha_m L_gate (Eq. app_ft_loss)."""
        m = self.fcfg
        l_act = self.action_decoder.loss(out.act, tg["act"], tg["act_mask"], discount=m.chunk_discount)
        lat = latent_losses(out.z_h, out.b_logit, out.z_l, LatentTargets.from_dict(tg),
                            self.cfg.policy.boundary_pos_weight)  # L_plan, L_exec, L_bd, as Stage II's
        loss = l_act + m.alpha_h * lat.plan + m.alpha_l * lat.exec + m.alpha_b * lat.bd
        metrics = {"loss/act": l_act.detach(), "loss/plan": lat.plan.detach(), "loss/exec": lat.exec.detach(),
                   "loss/bd": lat.bd.detach()}
        if self.subgoal is not None:
            l_sub = masked_mean((self.subgoal(out.x_tilde) - tg["sub"]).pow(2).mean(-1), tg["sub_mask"])  # (B,W,J) -> ()
            loss = loss + m.subgoal_weight * l_sub
            metrics["loss/subgoal"] = l_sub.detach()
        if self.subgoal_horizon is not None:
            l_hor = masked_mean((self.subgoal_horizon(out.x_tilde) - tg["sub_h"]).pow(2).mean(-1), tg["sub_h_mask"])
            loss = loss + m.subgoal_weight * l_hor
            metrics["loss/subgoal_horizon"] = l_hor.detach()
        if self.subgoal_ttg is not None:
            l_ttg = masked_mean((self.subgoal_ttg(out.x_tilde) - tg["ttg"]).pow(2).mean(-1), tg["ttg_mask"])  # (B,W,1) -> ()
            loss = loss + m.subgoal_weight * l_ttg
            metrics["loss/time_to_go"] = l_ttg.detach()
        if self.memory is not None:
            l_gate, gm = gate_loss(out.write_logit, out.alpha_r, tg["b"], tg["b_mask"], tg["step"], m.lambda_r, m.lambda_w,
                                   pos_weight=m.gate_pos_weight)
            loss = loss + m.alpha_m * l_gate
            sm = tg["step"].float()
            metrics.update(gm)
            metrics["loss/gate"] = l_gate.detach()
            if self.memory.token_decoder is not None:  # memory.token_recon: the tokens keep their step's x (L_rec)
                l_rec = self.memory.recon_loss(out.gamma, out.x, tg["step"])
                loss = loss + self.mcfg.token_recon * l_rec
                metrics["loss/token_recon"] = l_rec.detach()
            metrics["mem/writes_per_step"] = ((out.written.float() * sm).sum() / sm.sum().clamp(min=1)).detach()
            metrics["mem/bank_size"] = ((out.bank_size.float() * sm).sum() / sm.sum().clamp(min=1)).detach()
            metrics["mem/alpha_r"] = ((out.alpha_r * sm).sum() / sm.sum().clamp(min=1)).detach()
        return loss, metrics

    def forward(self, batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """L_ft of a window batch. With ``memory.carry_across_windows`` (training) each row starts from the bank its
        previous window ended with, and leaves this window's final bank for its next one."""
        carry = self.carry if self.training else None
        init = None if carry is None else carry.start(batch, self.memory)  # (B, N_max, D_m) bank per row, or None
        out, tg, stats = self.run_parallel(batch, init=init)
        if carry is not None:
            carry.end(batch, out.bank, tg["W"])
        loss, metrics = self.loss(out, tg)
        metrics.update(stats)
        metrics["mem/teacher"] = torch.tensor(float(self.teacher_forcing and self.memory is not None))
        return loss, metrics

    # ---- sequential (inference) -------------------------------------------------------------------------------
    def init_state(self, batch: int, device=None) -> MemoryState | None:
        if self.memory is None:
            return None
        return self.memory.init_state(batch, device=device)

    def step(self, obs: dict, state: MemoryState | None, teacher: dict | None = None,
             valid: Tensor | None = None, x: Tensor | None = None) -> PassOutput:
        """One decision step: obs with (B, 1, ...) tensors -> PassOutput with T = 1; writes into ``state``.

        ``teacher`` (tests / the sequential reference of the parallel pass): {"zh": (B,1,D_h), "zl": (B,1,K,D_l),
        "zl_mask": (B,1,K), "write": (B,)} writes gamma^teach where write is set instead of using alpha^w > eta.
        ``valid`` (B,) bool: steps outside an episode (padding) never write. ``x`` (B, 1, D): a precomputed encoding.
        """
        x = self.encode(obs) if x is None else x  # (B, 1, D)
        if self.memory is None:
            return self._no_memory_pass(x, obs)
        r = self.memory.read_step(x[:, 0], state)
        out = self._heads(x, r.x_tilde[:, None], r.c_m[:, None], r.alpha_r[:, None], obs, r.bank_size[:, None])
        if teacher is not None:
            gamma = self.teacher_tokens(x, teacher["zh"], teacher["zl"], teacher["zl_mask"])[:, 0]
            write = teacher["write"].bool()
        else:
            gamma, write = out.gamma[:, 0], out.written[:, 0]
        if valid is not None:
            write = write & valid.bool()
        out.written = write[:, None]
        self.memory.write_step(state, gamma, write, alpha_r=r.alpha_r, alpha_w=torch.sigmoid(out.write_logit[:, 0]))
        return out

    def run_sequential(self, batch: dict, teacher: bool | None = None, batched_encoder: bool = False,
                       init: MemoryState | None = None) -> tuple[PassOutput, dict]:
        """The step-by-step reference of run_parallel on the same window (a Python loop over time).

        ``batched_encoder``: encode all steps in one call first (x_t does not depend on memory), loop only over the
        memory recurrence; otherwise every step runs the whole model, as the deployed policy does. ``init``: the bank
        at the window start (not modified; None = empty); the output's ``bank`` is the bank after the last step.
        """
        tg = self._targets(batch)
        teacher = self.teacher_forcing if teacher is None else teacher
        B, W = tg["step"].shape
        if init is None:
            state = self.init_state(B, device=tg["step"].device)
        else:  # write_step rebinds the state's tensors, so a shallow copy leaves ``init`` as it was
            state = dataclasses.replace(init, alpha_r_log=[], alpha_w_log=[], write_log=[])
        x_all = self.encode(tg["obs"]) if batched_encoder else None  # (adds the planner tokens to tg["obs"])
        outs = []
        for t in range(W):
            obs = {k: (v[:, t : t + 1] if torch.is_tensor(v) else v) for k, v in tg["obs"].items()}
            te = None
            if teacher and self.memory is not None:
                te = {"zh": tg["zh"][:, t : t + 1], "zl": tg["zl"][:, t : t + 1], "zl_mask": tg["zl_mask"][:, t : t + 1],
                      "write": (tg["b"][:, t] > 0.5) & tg["b_mask"][:, t]}
            x_t = None if x_all is None else x_all[:, t : t + 1]
            outs.append(self.step(obs, state, teacher=te, valid=tg["step"][:, t], x=x_t))
        out = stack_outputs(outs)
        out.bank = state
        return out, tg


def stack_outputs(outs: list[PassOutput]) -> PassOutput:
    """Concatenate T = 1 step outputs along time."""
    def cat(get: Callable[[PassOutput], Tensor | None]) -> Tensor | None:
        vals = [get(o) for o in outs]
        return None if vals[0] is None else torch.cat(vals, 1)

    act = ActionOutput(actions=cat(lambda o: o.act.actions), logits=cat(lambda o: o.act.logits),
                       means=cat(lambda o: o.act.means), log_std=cat(lambda o: o.act.log_std))
    kw = {f.name: cat(lambda o, n=f.name: getattr(o, n)) for f in fields(PassOutput) if f.name not in ("act", "bank")}
    return PassOutput(act=act, **kw)


class WindowCarry:
    """The bank each batch row carries from one training window to the next (``memory.carry_across_windows``).

    The stream batches give row r of every batch either the next window of the episode row r played in the previous
    batch (it starts at that window's end) or the first window of a new episode (it starts at step 0, with an empty
    bank). ``start`` checks which, from the batch's episode index and first timestep, and returns the initial banks;
    ``end`` keeps the final ones. A row that does neither is an error: the batches do not come in streams.
    """

    def __init__(self):
        self.state: MemoryState | None = None  # (B rows) the bank after each row's previous window, detached
        self.episode: Tensor | None = None  # (B,) long: the episode each row played
        self.next_start: Tensor | None = None  # (B,) long: the step the row's next window of that episode starts at

    def start(self, batch: dict, memory: GatedMemory) -> MemoryState:
        """The bank each row of ``batch`` starts from: (B, N_max, D_m) tokens, counts, summary."""
        for key in (C.EPISODE_INDEX, C.TIMESTEP):
            _require(batch, key, "memory.carry_across_windows tells a row's next window from a new episode by it")
        episode, start = batch[C.EPISODE_INDEX].long(), batch[C.TIMESTEP][:, 0].long()  # (B,), (B,)
        B, device = episode.shape[0], episode.device
        new = start == 0
        if self.state is None or self.state.tokens.shape[0] != B:
            goes_on = torch.zeros_like(new)
            self.state = memory.init_state(B, device=device)
        else:
            goes_on = (episode == self.episode.to(device)) & (start == self.next_start.to(device))
        lost = ~new & ~goes_on
        if lost.any():
            r = int(lost.nonzero()[0, 0])
            was = "nothing" if self.episode is None or self.episode.shape[0] != B else (
                f"episode {int(self.episode[r])} up to step {int(self.next_start[r])}")
            raise DataError(f"memory.carry_across_windows: batch row {r} holds episode {int(episode[r])} from step "
                            f"{int(start[r])}, but that row played {was} before: the rows must continue their episodes "
                            "window by window (himem.data.sampler.StreamBatches, as stage3.train uses), or set "
                            "memory.carry_across_windows=false")
        return self.state.keep_rows(goes_on & ~new)

    def end(self, batch: dict, bank: MemoryState, W: int) -> None:
        """Keep the bank after the batch's windows of W decision steps, for each row's next window."""
        self.state = bank
        self.episode = batch[C.EPISODE_INDEX].long().detach()
        self.next_start = batch[C.TIMESTEP][:, 0].long().detach() + W

    def state_dict(self) -> dict[str, Tensor]:
        """The carried banks as tensors (for checkpoints, so a resumed run goes on with them); {} before a batch."""
        if self.state is None or self.episode is None:
            return {}
        st = self.state
        return {"tokens": st.tokens, "count": st.count, "evicted": st.evicted, "evicted_sum": st.evicted_sum,
                "slot_steps": st.slot_steps, "episode": self.episode, "next_start": self.next_start}

    def load_state_dict(self, d: dict[str, Tensor], device=None) -> None:
        """Restore what ``state_dict`` gave ({} empties every row)."""
        if not d:
            self.state = self.episode = self.next_start = None
            return
        d = {k: v.to(device) for k, v in d.items()}
        self.state = MemoryState(tokens=d["tokens"], count=d["count"], evicted=d["evicted"], evicted_sum=d["evicted_sum"],
                                 slot_steps=d["slot_steps"])
        self.episode, self.next_start = d["episode"], d["next_start"]
