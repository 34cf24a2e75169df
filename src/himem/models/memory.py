"""The gated memory bank of HiMem-WAM (paper Eqs. memory_read_main, memory_write_main, app_mem_retrieval..app_mem_update).

The bank M_t is a set of at most N_max continuous skill-level tokens. At step t:

    c^m_t   = Attn(W_q x_t, W_k M_t, W_v M_t)          (zero when M_t is empty)
    alpha^r = sigma(G_r(x_t, c^m_t))                    read gate (scalar)
    x~_t    = x_t + alpha^r W_m c^m_t                   memory-adapted state
    alpha^w = sigma(G_w(x~_t, z^h_t, b_t))              write gate (scalar)
    gamma_t = Gamma_psi(x~_t, z^h_t, Pool(Z^l))         candidate token
    M_{t+1} = U_psi(M_t, gamma_t) if write_t else M_t   (write_t = alpha^w > eta, or b_bar_t in warmup)

``memory.null_slot`` (our option; off in every preset) adds one learned key per head whose value is 0 to the slots the
softmax runs over. The paper's retrieval is a convex mix, so one copy of a token reads as much as four; with the null
slot the weight on matching tokens is n e^s / (e^s0 + n e^s), which grows with their number n, so c^m can carry a
count. c^m stays exactly 0 on an empty bank (all weight on the null slot).

``memory.token_recon`` (our option; off in every preset) adds L_rec to Stage III's loss: a linear decoder recovers
each candidate token's step state x_t (stop-gradient, standardised), so a token keeps what its step saw even where
the action loss does not ask for it yet (``GatedMemory.recon_loss``).

``memory.time_tag`` (our option; off in every preset) adds to each raw token's key a learned map of when it was
written: k_c = W_k gamma_c + W_tau phi(tau_c), phi = sinusoidal features of the episode step tau_c (``time_features``).
W_tau starts at zero, so the read starts as the paper's. A query can then single out the tokens of one episode
phase, such as a cue shown only in the first steps, among later tokens whose content looks alike.

Two ways to run it, which agree (tested):

* ``step()``-style (``read_step`` / ``write_step`` on a ``MemoryState``): one step at a time, for inference.
  Cost per step is O(N_max), independent of the episode length.
* ``read_parallel``: all T steps of a window at once, for training. Given the candidate tokens gamma_tau and
  write flags w_tau of every step, the bank at step t is a *function of the written prefix* tau < t, so
  retrieval is masked attention over the T candidates (mask: tau < t, written, not evicted) plus one
  summary slot per t. With an initial state (the bank carried from the episode's previous window,
  ``memory.carry_across_windows``) its raw tokens are candidates too, visible to every step of the window, and its
  summary counts in every step's summary; ``state_after`` gives the bank after the window's last step, the next
  window's initial state.

**Compression U_psi (the paper leaves it open).** Append; when a write would exceed N_max, the oldest raw
tokens are folded into a single *summary slot* holding the running mean of every evicted token (slot 0,
tagged with a learned ``summary_embed`` so attention can tell it apart). The bank therefore holds the
N_max - 1 most recent tokens plus the mean of all older ones. We chose this over "merge the most similar
adjacent pair" (MemoryVLA-style) because the result is a prefix-computable function of the written tokens:
with n_t writes before t, e_t = n_t - (N_max - 1) tokens are evicted (when n_t > N_max) and the summary is
mean(gamma of writes 1..e_t). The parallel pass computes it exactly with one masked matmul, so parallel and
sequential agree to float rounding (summation order). Similar-pair merging is order dependent and would need a
sequential scan. It is the "averaging the two oldest" candidate of PAPER-NOTES with equal weights instead of
exponentially decaying ones, so old events are not washed out. No learned compressor: it would make the
parallel pass a scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from himem.config.memory import MemoryConfig
from himem.errors import ConfigError, DataError
from himem.models.action_decoder import masked_mean
from himem.models.encoder import PixelQuery, SpatialQuery

TIME_FREQS = 8  # memory.time_tag: sinusoids of periods 2 pi 2^i steps, i < 8 (episodes of a few hundred steps)


def time_features(steps: Tensor) -> Tensor:
    """phi(tau): steps (...) long -> (..., 2 * TIME_FREQS) float, [sin(tau / 2^i), cos(tau / 2^i)] for i < TIME_FREQS."""
    freqs = torch.pow(2.0, -torch.arange(TIME_FREQS, device=steps.device, dtype=torch.float32))  # (F,)
    ang = steps.float().unsqueeze(-1) * freqs  # (..., F)
    return torch.cat([torch.sin(ang), torch.cos(ang)], -1)


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


@dataclass
class MemoryRead:
    """What one read produces, per step. Shapes (B, T, ...) in the parallel pass, (B, ...) in a step."""

    c_m: Tensor  # (B, T, D) retrieved context c^m_t (exactly 0 where the bank is empty)
    alpha_r: Tensor  # (B, T) read gate in (0, 1)
    x_tilde: Tensor  # (B, T, D) memory-adapted state x~_t
    bank_size: Tensor  # (B, T) long: number of occupied slots of M_t (<= N_max)


@dataclass
class MemoryState:
    """Per-episode memory of a batch of B parallel episodes (inference / the sequential pass).

    Slot layout: ``tokens[:, :count]`` are occupied. Once anything was evicted (``evicted > 0``) slot 0 is the
    summary (running mean of the ``evicted`` oldest tokens) and slots 1.. hold raw tokens oldest first;
    before that all occupied slots are raw tokens, oldest first.
    """

    tokens: Tensor  # (B, N_max, D_m) slot contents
    count: Tensor  # (B,) long: occupied slots
    evicted: Tensor  # (B,) long: tokens folded into the summary slot (0 = no summary yet)
    evicted_sum: Tensor  # (B, D_m) sum of the evicted tokens (the summary is evicted_sum / evicted)
    slot_steps: Tensor  # (B, N_max) long: step t at which the slot's token was written (summary: newest folded); -1 empty
    step: int = 0  # steps seen since reset (the t of the next read)
    # gate logs, one entry per step (each (B,)): read gate, write gate, write decision
    alpha_r_log: list[Tensor] = field(default_factory=list)
    alpha_w_log: list[Tensor] = field(default_factory=list)
    write_log: list[Tensor] = field(default_factory=list)

    @classmethod
    def empty(cls, batch: int, max_tokens: int, token_dim: int, device=None, dtype=torch.float32) -> MemoryState:
        return cls(
            tokens=torch.zeros(batch, max_tokens, token_dim, device=device, dtype=dtype),
            count=torch.zeros(batch, dtype=torch.long, device=device),
            evicted=torch.zeros(batch, dtype=torch.long, device=device),
            evicted_sum=torch.zeros(batch, token_dim, device=device, dtype=dtype),
            slot_steps=torch.full((batch, max_tokens), -1, dtype=torch.long, device=device),
        )

    def reset(self) -> None:
        """Empty the bank in place (start of a new episode)."""
        self.tokens.zero_()
        self.count.zero_()
        self.evicted.zero_()
        self.evicted_sum.zero_()
        self.slot_steps.fill_(-1)
        self.step = 0
        self.alpha_r_log.clear()
        self.alpha_w_log.clear()
        self.write_log.clear()

    @property
    def max_tokens(self) -> int:
        return self.tokens.shape[1]

    def valid_mask(self) -> Tensor:
        """(B, N_max) bool: occupied slots."""
        return torch.arange(self.max_tokens, device=self.count.device)[None] < self.count[:, None]

    def summary_mask(self) -> Tensor:
        """(B, N_max) bool: the slot that holds the summary of evicted tokens (slot 0 once evicted > 0)."""
        m = torch.zeros_like(self.slot_steps, dtype=torch.bool)
        m[:, 0] = self.evicted > 0
        return m

    def raw_mask(self) -> Tensor:
        """(B, N_max) bool: occupied slots that hold a raw token (every occupied slot but the summary)."""
        return self.valid_mask() & ~self.summary_mask()

    def keep_rows(self, keep: Tensor) -> MemoryState:
        """A detached copy with the rows where ``keep`` (B,) bool is False emptied (a new episode starts there).

        The gate logs are not copied: a carried training state has none.
        """
        k = keep.to(device=self.count.device, dtype=torch.bool)
        return MemoryState(
            tokens=torch.where(k[:, None, None], self.tokens.detach(), torch.zeros_like(self.tokens)),
            count=torch.where(k, self.count, torch.zeros_like(self.count)),
            evicted=torch.where(k, self.evicted, torch.zeros_like(self.evicted)),
            evicted_sum=torch.where(k[:, None], self.evicted_sum.detach(), torch.zeros_like(self.evicted_sum)),
            slot_steps=torch.where(k[:, None], self.slot_steps, torch.full_like(self.slot_steps, -1)),
            step=self.step,
        )


class GatedMemory(nn.Module):
    """Read gate, write gate, candidate-token network and retrieval attention (state lives in MemoryState)."""

    def __init__(self, cfg: MemoryConfig, state_dim: int, skill_dim: int, latent_dim: int):
        super().__init__()
        if state_dim % cfg.heads != 0:
            raise DataError(
                f"memory.heads={cfg.heads} must divide the state width policy.hidden_dim={state_dim}; "
                f"set memory.heads to a divisor of {state_dim}"
            )
        self.cfg = cfg
        self.d, self.d_m, self.h = state_dim, cfg.token_dim, cfg.heads
        self.dh = cfg.attn_dim // cfg.heads  # query/key width per head
        self.dv = state_dim // cfg.heads  # value width per head (c^m has the width D of x_t)
        self.q = nn.Linear(state_dim, cfg.attn_dim)  # W_q
        self.k = nn.Linear(cfg.token_dim, cfg.attn_dim)  # W_k
        self.v = nn.Linear(cfg.token_dim, state_dim)  # W_v
        self.summary_embed = nn.Parameter(torch.zeros(cfg.token_dim))  # tags the summary slot
        # memory.null_slot: a key per head whose value is 0; retrieval's softmax counts it beside the bank's slots
        self.null_key = nn.Parameter(torch.zeros(cfg.heads, self.dh)) if cfg.null_slot else None
        # memory.time_tag: W_tau, the key of a raw token's write step (zero at init: the paper's read at the start)
        self.time_key = nn.Linear(2 * TIME_FREQS, cfg.attn_dim, bias=False) if cfg.time_tag else None
        if self.time_key is not None:
            nn.init.zeros_(self.time_key.weight)
        self.read_gate = _mlp(2 * state_dim, cfg.gate_hidden, 1)  # G_r(x_t, c^m_t)
        self.w_m = nn.Linear(state_dim, state_dim, bias=False)  # W_m
        self.write_gate = _mlp(state_dim + skill_dim + 1, cfg.gate_hidden, 1)  # G_w(x~_t, z^h_t, b_t)
        self.token_net = _mlp(state_dim + skill_dim + latent_dim, cfg.gate_hidden, cfg.token_dim)  # Gamma_psi
        # memory.token_recon: a linear map from a token back to the encoder state of its step (training only: L_rec)
        self.token_decoder = nn.Linear(cfg.token_dim, state_dim) if cfg.token_recon > 0 else None
        # W_m starts at zero: at the start of Stage III x~ = x exactly, so the Stage-II planner/executor see the
        # inputs they were trained on; W_m still gets gradient (alpha^r c^m dL/dx~), the rest follows.
        nn.init.zeros_(self.w_m.weight)
        nn.init.normal_(self.summary_embed, std=0.02)

    # ---- small pieces shared by both passes --------------------------------------------------------------------
    def _gate_read(self, x: Tensor, c_m: Tensor) -> tuple[Tensor, Tensor]:
        alpha_r = torch.sigmoid(self.read_gate(torch.cat([x, c_m], -1)).squeeze(-1))  # (..., )
        x_tilde = x + alpha_r.unsqueeze(-1) * self.w_m(c_m)  # c_m = 0 on an empty bank, so x~ = x there
        return alpha_r, x_tilde

    @staticmethod
    def _retrieval_probs(logits: Tensor, mask: Tensor, null_logit: Tensor | None) -> Tensor:
        """Attention weights over the slots (..., S) under mask; 0 on a row with no valid slot. With ``null_logit``
        (...,) the softmax also counts the null slot, whose weight is dropped (its value is 0)."""
        logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
        if null_logit is None:
            return torch.softmax(logits, -1) * mask
        probs = torch.softmax(torch.cat([logits, null_logit.unsqueeze(-1)], -1), -1)[..., :-1]
        return probs * mask

    def write_logit(self, x_tilde: Tensor, z_h: Tensor, b_hat: Tensor) -> Tensor:
        """Pre-sigmoid write gate G_w(x~_t, z^h_t, b_t): (..., D), (..., D_h), (...) -> (...)."""
        return self.write_gate(torch.cat([x_tilde, z_h, b_hat.unsqueeze(-1)], -1)).squeeze(-1)

    def candidate(self, state: Tensor, z_h: Tensor, pooled_latent: Tensor) -> Tensor:
        """gamma = Gamma_psi(state, z^h, Pool(Z^l)): (..., D), (..., D_h), (..., D_l) -> (..., D_m)."""
        return self.token_net(torch.cat([state, z_h, pooled_latent], -1))

    def recon_loss(self, gamma: Tensor, x: Tensor, mask: Tensor) -> Tensor:
        """L_rec (memory.token_recon): how well a linear decoder recovers x_t from the candidate token gamma_t.

        gamma (B, T, D_m), x (B, T, D), mask (B, T) bool (steps inside the episode) -> (). The target is x detached and
        standardised per dim over the batch's masked steps, so every direction of x counts alike (a cue coded in a
        low-variance direction as much as the arm's position). Gradient reaches the decoder and, through gamma, the
        token network and what feeds it; never the target.
        """
        if self.token_decoder is None:
            raise ConfigError("GatedMemory.recon_loss: memory.token_recon=0 builds no token decoder; set memory.token_recon > 0")
        m = mask.to(x.dtype).unsqueeze(-1)  # (B, T, 1)
        n = m.sum().clamp(min=1.0)
        with torch.no_grad():
            mu = (x * m).sum((0, 1)) / n  # (D,)
            sd = (((x - mu) ** 2 * m).sum((0, 1)) / n).sqrt().clamp(min=1e-4)
            target = (x - mu) / sd  # (B, T, D)
        return masked_mean((self.token_decoder(gamma) - target).pow(2).mean(-1), mask)  # (B, T) -> ()

    # ---- parallel (training) ---------------------------------------------------------------------------------------
    def bank_masks(self, written: Tensor, init: MemoryState | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """From per-step write flags (B, T) bool, the bank of every step t as masks over the window's candidates.

        Candidates (axis c, S = P + T of them): the N_max slots of ``init`` (P = N_max; P = 0 without an init, the bank
        starting empty), then the T steps of the window (c = P + tau). An init slot is a candidate when it holds a raw
        token; it is visible to every step. Returns raw (B, T, S) [t, c]: candidate c sits raw in M_t; evict (B, T, S):
        c is folded into M_t's summary; n_evicted (B, T) long: tokens in M_t's summary, counting the init's e0 earlier
        ones (which only the init's summary holds). With r_c = e0 + (writes before c) the rank of a write among the
        episode's writes, n_t = the writes before t and e_t = n_t - (N_max - 1) if n_t > N_max else 0:
        raw = visible & written & r_c >= e_t, evict = visible & written & r_c < e_t.
        """
        B, T = written.shape
        n_max = self.cfg.max_tokens
        if init is None:
            prior = written.new_zeros(B, 0)  # (B, 0)
            e0 = torch.zeros(B, dtype=torch.long, device=written.device)
        else:
            prior, e0 = init.raw_mask(), init.evicted  # (B, N_max), (B,)
        P = prior.shape[1]
        cand = torch.cat([prior, written], 1)  # (B, S) written candidates
        w = cand.long()
        rank = e0[:, None] + torch.cumsum(w, 1) - w  # (B, S) rank r_c of a write at c
        n_before = rank[:, P:]  # (B, T) writes before t (the rank a write at t gets)
        n_evicted = torch.where(n_before > n_max, n_before - (n_max - 1), torch.zeros_like(n_before))  # (B, T)
        visible = torch.ones(T, P + T, dtype=torch.bool, device=written.device).tril(P - 1)  # [t, c]: c < P + t
        prior_w = visible[None] & cand[:, None, :]  # (B, T, S)
        rank = rank[:, None, :]  # (B, 1, S)
        raw = prior_w & (rank >= n_evicted[:, :, None])
        evict = prior_w & (rank < n_evicted[:, :, None])
        return raw, evict, n_evicted

    def read_parallel(self, x: Tensor, gamma: Tensor, written: Tensor, init: MemoryState | None = None,
                      steps: Tensor | None = None) -> MemoryRead:
        """x (B, T, D) states, gamma (B, T, D_m) candidate tokens, written (B, T) bool -> MemoryRead over all t.

        ``init``: the bank at the window start (carried from the episode's previous window); None = empty.
        ``steps`` (B, T) long: each step's index in its episode, the write step a token's key is tagged with
        (needed with memory.time_tag; the init's tokens carry theirs in ``slot_steps``).
        """
        B, T, _ = x.shape
        if self.time_key is not None and steps is None:
            raise DataError("GatedMemory.read_parallel: memory.time_tag tags each token's key with its write step; pass "
                            "steps=(B, T) episode step indices (the batch's timestep)")
        raw, evict, n_evicted = self.bank_masks(written, init)  # (B,T,S), (B,T,S), (B,T); S = P + T candidates
        cand = gamma if init is None else torch.cat([init.tokens.to(gamma.dtype), gamma], 1)  # (B, S, D_m)
        S = cand.shape[1]
        folded = evict.to(gamma.dtype) @ cand  # (B, T, D_m) sum of the candidates folded into M_t's summary
        if init is not None:
            folded = folded + init.evicted_sum.to(gamma.dtype)[:, None]  # and the tokens folded before the window
        summary = folded / n_evicted.clamp(min=1).unsqueeze(-1).to(gamma.dtype)  # (B, T, D_m)
        has_summary = n_evicted > 0  # (B, T)
        summary = summary + self.summary_embed
        q = self.q(x).view(B, T, self.h, self.dh)  # (B, T, H, dh)
        k = self.k(cand)  # (B, S, attn)   keys of the raw candidates (index c)
        if self.time_key is not None:  # + W_tau phi(write step of c)
            cand_steps = steps if init is None else torch.cat([init.slot_steps, steps], 1)  # (B, S)
            k = k + self.time_key(time_features(cand_steps).to(k.dtype))
        k = k.view(B, S, self.h, self.dh)  # (B, S, H, dh)
        v = self.v(cand).view(B, S, self.h, self.dv)  # (B, S, H, dv)
        ks = self.k(summary).view(B, T, self.h, self.dh)  # (B, T, H, dh)  the summary slot of step t
        vs = self.v(summary).view(B, T, self.h, self.dv)
        scale = 1.0 / math.sqrt(self.dh)
        logits_raw = torch.einsum("bthd,bshd->bhts", q, k) * scale  # (B, H, T, S)
        logits_sum = torch.einsum("bthd,bthd->bht", q, ks).unsqueeze(-1) * scale  # (B, H, T, 1)
        logits = torch.cat([logits_raw, logits_sum], -1)  # (B, H, T, S+1)
        mask = torch.cat([raw, has_summary.unsqueeze(-1)], -1).unsqueeze(1)  # (B, 1, T, S+1)
        probs = self._retrieval_probs(logits, mask, torch.einsum("bthd,hd->bht", q, self.null_key) * scale
                                      if self.null_key is not None else None)  # (B, H, T, S+1)
        out = torch.einsum("bhts,bshd->bthd", probs[..., :S], v) + probs[..., S].permute(0, 2, 1).unsqueeze(-1) * vs
        c_m = out.reshape(B, T, self.d)  # (B, T, D)
        bank_size = raw.sum(-1) + has_summary.long()  # (B, T)
        alpha_r, x_tilde = self._gate_read(x, c_m)
        return MemoryRead(c_m=c_m, alpha_r=alpha_r, x_tilde=x_tilde, bank_size=bank_size)

    @torch.no_grad()
    def state_after(self, gamma: Tensor, written: Tensor, steps: Tensor, init: MemoryState | None = None) -> MemoryState:
        """The bank after the window's last step, M_T, as a detached MemoryState: the next window's ``init``.

        gamma (B, T, D_m) and written (B, T) bool: the window's candidates and write flags (as for read_parallel);
        steps (B, T) long: each step's index in its episode (``slot_steps``). It is the state ``write_step`` leaves after
        the same T writes on ``init`` (tested); ``step`` is init.step + T (rows of a carried training state may sit at
        different steps of their episodes: their ``slot_steps`` are per row).
        """
        with torch.autocast(gamma.device.type, enabled=False):  # the carried bank (and its running sum) stays float32
            return self._state_after(gamma.float(), written, steps, init)

    def _state_after(self, gamma: Tensor, written: Tensor, steps: Tensor, init: MemoryState | None) -> MemoryState:
        B, T = written.shape
        n = self.cfg.max_tokens
        ext = torch.cat([written, written.new_zeros(B, 1)], 1)  # one more step, t = T, whose bank holds every write
        raw, evict, n_evicted = self.bank_masks(ext, init)
        raw, evict, e = raw[:, T, :-1], evict[:, T, :-1], n_evicted[:, T]  # (B, S), (B, S), (B,): M_T (the extra step
        #                                                                     itself is no candidate)
        cand = gamma if init is None else torch.cat([init.tokens.float(), gamma], 1)  # (B, S, D_m)
        cand_steps = steps if init is None else torch.cat([init.slot_steps, steps], 1)  # (B, S)
        has_summary = e > 0  # (B,)
        ev_sum = (evict.to(cand.dtype)[:, None] @ cand)[:, 0]  # (B, D_m)
        newest = torch.where(evict, cand_steps, torch.full_like(cand_steps, -1)).amax(1)  # (B,) newest folded step
        if init is not None:
            ev_sum = ev_sum + init.evicted_sum.float()
            newest = torch.maximum(newest, torch.where(init.evicted > 0, init.slot_steps[:, 0], -1))
        # raw tokens keep their order, oldest first, after the summary slot (slot 0) when there is one
        slot = torch.cumsum(raw.long(), 1) - 1 + has_summary.long()[:, None]  # (B, S)
        at = raw[:, None, :] & (slot[:, None, :] == torch.arange(n, device=raw.device)[None, :, None])  # (B, N, S)
        tokens = at.to(cand.dtype) @ cand  # (B, N, D_m)
        slot_steps = torch.where(at.any(-1), (at.long() * cand_steps[:, None, :]).sum(-1), -1)  # (B, N)
        tokens[:, 0] = torch.where(has_summary[:, None], ev_sum / e.clamp(min=1)[:, None].to(cand.dtype), tokens[:, 0])
        slot_steps[:, 0] = torch.where(has_summary, newest, slot_steps[:, 0])
        return MemoryState(tokens=tokens, count=raw.sum(1) + has_summary.long(), evicted=e, evicted_sum=ev_sum,
                           slot_steps=slot_steps, step=(0 if init is None else init.step) + T)

    # ---- sequential (inference) ------------------------------------------------------------------------------------
    def init_state(self, batch: int, device=None, dtype=torch.float32) -> MemoryState:
        return MemoryState.empty(batch, self.cfg.max_tokens, self.cfg.token_dim, device=device, dtype=dtype)

    def read_step(self, x: Tensor, state: MemoryState) -> MemoryRead:
        """x (B, D) -> MemoryRead with (B, ...) fields: retrieval from the current bank M_t (does not modify it)."""
        B = x.shape[0]
        if state.tokens.shape[0] != B:
            raise DataError(f"memory state holds {state.tokens.shape[0]} episodes, got a batch of {B}; call reset/init_state")
        n = state.max_tokens
        valid = state.valid_mask()  # (B, N)
        slots = state.tokens + state.summary_mask().unsqueeze(-1).to(state.tokens.dtype) * self.summary_embed
        q = self.q(x).view(B, self.h, self.dh)  # (B, H, dh)
        k = self.k(slots)  # (B, N, attn)
        if self.time_key is not None:  # raw slots' keys + W_tau phi(write step); the summary slot is untagged
            tag = self.time_key(time_features(state.slot_steps).to(k.dtype))  # (B, N, attn)
            k = k + tag * state.raw_mask().unsqueeze(-1).to(k.dtype)
        k = k.view(B, n, self.h, self.dh)  # (B, N, H, dh)
        v = self.v(slots).view(B, n, self.h, self.dv)  # (B, N, H, dv)
        logits = torch.einsum("bhd,bnhd->bhn", q, k) / math.sqrt(self.dh)  # (B, H, N)
        m = valid.unsqueeze(1)  # (B, 1, N)
        probs = self._retrieval_probs(logits, m, torch.einsum("bhd,hd->bh", q, self.null_key) / math.sqrt(self.dh)
                                      if self.null_key is not None else None)  # (B, H, N)
        c_m = torch.einsum("bhn,bnhd->bhd", probs, v).reshape(B, self.d)  # (B, D)
        alpha_r, x_tilde = self._gate_read(x, c_m)
        return MemoryRead(c_m=c_m, alpha_r=alpha_r, x_tilde=x_tilde, bank_size=state.count.clone())

    @torch.no_grad()
    def write_step(self, state: MemoryState, gamma: Tensor, write: Tensor, alpha_r: Tensor | None = None,
                   alpha_w: Tensor | None = None) -> MemoryState:
        """U_psi: append gamma (B, D_m) where write (B,) is True; fold the oldest raw tokens past N_max. Advances step."""
        tokens, n = state.tokens, state.max_tokens
        write = write.to(torch.bool)
        gamma = gamma.to(tokens.dtype)
        t = state.step
        idx = torch.arange(n, device=tokens.device)[None]  # (1, N)
        # append into the first free slot
        append = write & (state.count < n)  # (B,)
        at = (idx == state.count[:, None]) & append[:, None]  # (B, N)
        new_tokens = torch.where(at.unsqueeze(-1), gamma[:, None], tokens)
        new_steps = torch.where(at, torch.full_like(state.slot_steps, t), state.slot_steps)
        # overflow: raws' = raws + [gamma]; keep the newest N-1 raws, fold the others into the summary
        overflow = write & (state.count == n)
        first = state.evicted == 0  # slot 0 is still raw
        r0 = torch.cat([tokens, gamma[:, None]], 1)  # (B, N+1) raws' when there is no summary yet
        r1 = torch.cat([tokens[:, 1:], gamma[:, None], torch.zeros_like(gamma[:, None])], 1)  # (B, N+1) with a summary
        s0 = torch.cat([state.slot_steps, torch.full_like(state.slot_steps[:, :1], t)], 1)
        s1 = torch.cat([state.slot_steps[:, 1:], torch.full_like(state.slot_steps[:, :1], t),
                        torch.full_like(state.slot_steps[:, :1], -1)], 1)
        raws = torch.where(first[:, None, None], r0, r1)
        steps = torch.where(first[:, None], s0, s1)
        n_fold = torch.where(first, 2, 1)  # (B,)
        fold = torch.arange(n + 1, device=tokens.device)[None] < n_fold[:, None]  # (B, N+1)
        ev_sum = state.evicted_sum + (raws * fold.unsqueeze(-1).to(raws.dtype)).sum(1)
        ev = state.evicted + n_fold
        kept = torch.where(first[:, None, None], r0[:, 2:], r1[:, 1:n])  # (B, N-1, D_m)
        kept_steps = torch.where(first[:, None], s0[:, 2:], s1[:, 1:n])
        newest_folded = torch.gather(steps, 1, (n_fold - 1)[:, None])  # (B, 1)
        over_tokens = torch.cat([(ev_sum / ev.unsqueeze(-1).to(ev_sum.dtype))[:, None], kept], 1)
        over_steps = torch.cat([newest_folded, kept_steps], 1)
        state.tokens = torch.where(overflow[:, None, None], over_tokens, new_tokens)
        state.slot_steps = torch.where(overflow[:, None], over_steps, new_steps)
        state.evicted_sum = torch.where(overflow[:, None], ev_sum, state.evicted_sum)
        state.evicted = torch.where(overflow, ev, state.evicted)
        state.count = state.count + append.long()
        state.step = t + 1
        if alpha_r is not None:
            state.alpha_r_log.append(alpha_r.detach().float().cpu())
        if alpha_w is not None:
            state.alpha_w_log.append(alpha_w.detach().float().cpu())
        state.write_log.append(write.detach().cpu())
        return state


def masked_mean_pool(z: Tensor, mask: Tensor | None = None) -> Tensor:
    """Pool(Z^l): mean over the chunk axis of z (..., K, D_l) over valid positions mask (..., K) -> (..., D_l).

    We pool by the mean (PAPER-NOTES "two poolings": mean or attention pooling); a chunk with no valid position
    pools to 0.
    """
    if mask is None:
        return z.mean(-2)
    m = mask.to(z.dtype).unsqueeze(-1)
    return (z * m).sum(-2) / m.sum(-2).clamp(min=1.0)


def gate_loss(write_logit: Tensor, alpha_r: Tensor, boundary: Tensor, bce_mask: Tensor, step_mask: Tensor,
              lambda_r: float, lambda_w: float, pos_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """L_gate (Eq. app_gate_loss) = mean_t [BCE(alpha^w_t, b_bar_t) + lambda_r |alpha^r_t| + lambda_w |alpha^w_t|].

    write_logit, alpha_r, boundary: (B, T); bce_mask (B, T) bool: b_bar_t labelled; step_mask (B, T) bool: step inside
    the episode (the L1 terms are averaged over these). Both gates are sigmoids, so |alpha| = alpha. Empty masks give 0.
    ``pos_weight`` weights the positive (boundary) terms of the BCE; 1 is the paper's plain BCE.
    """
    alpha_w = torch.sigmoid(write_logit)
    bm, sm = bce_mask.to(write_logit.dtype), step_mask.to(write_logit.dtype)
    pw = torch.tensor(float(pos_weight), dtype=write_logit.dtype, device=write_logit.device)
    bce = F.binary_cross_entropy_with_logits(write_logit, boundary.to(write_logit.dtype), pos_weight=pw, reduction="none")
    bce = (bce * bm).sum()
    bce = bce / bm.sum().clamp(min=1.0)
    l1_r = (alpha_r.abs() * sm).sum() / sm.sum().clamp(min=1.0)
    l1_w = (alpha_w.abs() * sm).sum() / sm.sum().clamp(min=1.0)
    loss = bce + lambda_r * l1_r + lambda_w * l1_w
    return loss, {"gate/bce": bce.detach(), "gate/l1_read": l1_r.detach(), "gate/l1_write": l1_w.detach()}


class MemorySpatialRead(nn.Module):
    """S(map, c^m): memory-conditioned queries over the current frame -> (B, T, D), added to x~ under the read gate.

    map (B, T, V, C, h, w) is the encoder's spatial-stage feature map of every view (policy.spatial_stage); each
    of Q queries is a linear function of c^m_t plus a learned offset (``himem.models.encoder.SpatialQuery``), so a
    remembered cue (a colour seen before it was hidden) can be matched against what is visible now, position by
    position, instead of through the fused x_t. The output layer starts at zero: at the start of Stage III x~ is
    exactly what it would be without it, as with W_m.
    """

    def __init__(self, channels: int, state_dim: int, queries: int, cameras: int, pixels_of: int = 0):
        super().__init__()

        self.d, self.cameras = state_dim, cameras
        # pixels_of = image size: the map is the frame itself (policy.spatial_source=pixels), queried by colour
        self.query = PixelQuery(state_dim, queries, cameras, pixels_of) if pixels_of else SpatialQuery(channels, state_dim, queries)
        self.out = nn.Linear(cameras * state_dim, state_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, fmap: Tensor, c_m: Tensor) -> Tensor:
        B, T, V = fmap.shape[:3]
        if V != self.cameras or c_m.shape[:2] != (B, T):
            raise DataError(f"MemorySpatialRead: expected map (B, T, V={self.cameras}, C, h, w) and c^m (B, T, D) with the "
                            f"same B, T; got {tuple(fmap.shape)} and {tuple(c_m.shape)}")
        cond = c_m[:, :, None].expand(B, T, V, self.d).reshape(-1, self.d)  # (B*T*V, D)
        tok = self.query(fmap.flatten(0, 2), cond).reshape(B, T, V * self.d)  # (B, T, V*D)
        return self.out(tok)  # (B, T, D)
