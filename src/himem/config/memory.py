"""Memory section: the bank, its read and write gates, and the teacher-forced warmup and fixed point that train them.

Eq. numbers refer to the paper (``shared/paper/himem-wam.tex``): memory_read_main / app_mem_read (read gate),
memory_write_main / app_mem_token / app_mem_update (write gate, candidate token, update U_psi),
app_teacher_memory / app_teacher_token (teacher-forced warmup). What decodes the actions is the ``decoder`` section,
how the policy acts at inference the ``inference`` section, and Stage III's loss weights, initialisation, freezing and
caching the ``finetune`` section.
"""

from __future__ import annotations

from dataclasses import dataclass

from himem.config.base import check


@dataclass
class MemoryConfig:
    # ---- memory bank ------------------------------------------------------------------------------------------
    enabled: bool = True  # False = the --no-memory ablation (c^m = 0, x~ = x, no bank, no gates, no L_gate)
    token_dim: int = 64  # D_m: width of a memory token gamma_t
    max_tokens: int = 8  # N_max: bank budget; past it the oldest raw tokens are folded into one summary slot
    heads: int = 2  # attention heads of the retrieval Attn(W_q x, W_k M, W_v M); must divide policy.hidden_dim
    attn_dim: int = 64  # total query/key width over all heads (divisible by heads)
    gate_hidden: int = 64  # hidden width of the gate MLPs G_r, G_w, of the token network Gamma_psi and of the subgoal head
    write_threshold: float = 0.5  # eta: a step writes when alpha^w > eta (after warmup and at inference)
    teacher_warmup_steps: int = 100  # optimizer steps of teacher-forced writes (b_bar = 1, gamma^teach); 0 = none
    fixed_point_iters: int = 16  # after warmup: max no-grad Jacobi passes that resolve the write flags/tokens
    fixed_point_tol: float = 1e-6  # stop the passes when no write flag changed and max |delta gamma| <= tol
    grad_unroll: int = 2  # after warmup: passes run with grad on top of the fixed point (>= 2 lets Gamma_psi learn)
    carry_across_windows: bool = False  # Stage III on data.window-step windows: each batch row plays one episode's
    #                                     windows in order and carries the bank from one window to the next (detached:
    #                                     truncated backprop), so training sees the bank deployment builds over the whole
    #                                     episode. False = an empty bank at every window start (windows then start at
    #                                     any step). Needs data.window > 0 (0 = whole episodes, nothing to carry)
    spatial_read: int = 0  # Q memory-conditioned queries over the current frame's spatial map (policy.spatial_stage); their
    #                        readout joins x~ under the read gate: x~ = x + alpha^r (W_m c^m + S(map, c^m)). 0 = off (the
    #                        paper's read). Lets a remembered cue be matched against what is visible (models/memory.py)
    null_slot: bool = False  # one learned key per head with a zero value beside the bank's slots (the softmax runs over
    #                          N + 1): the mass retrieval puts on matching tokens then grows with their number, so c^m
    #                          can count events (n presses). False = the paper's Attn(W_q x, W_k M, W_v M) over M alone,
    #                          a convex mix that is the same for one matching token as for four. c^m stays 0 on an empty bank
    token_recon: float = 0.0  # weight of L_rec in Stage III's loss: a linear decoder maps each candidate token gamma_t
    #                           back to the (stop-gradient, batch-standardised) encoder state x_t, so the tokens keep what
    #                           the frame showed when they were written (a cue seen once) whether or not the action loss
    #                           asks for it yet. 0 = off (the paper's tokens are shaped by the task loss alone)
    time_tag: bool = False  # each raw token's retrieval key adds a learned linear map (zero at init) of sinusoidal
    #                         features of the episode step it was written at, so a query can ask for the tokens of an
    #                         episode phase (a cue shown only at the start) whatever they hold. The values are untagged,
    #                         and so is the summary slot. At inference the step is the bank's own count, which is the
    #                         episode step when the model runs every step (the policy's default update_memory).
    #                         False = the paper's keys W_k M, from the token alone

    def __post_init__(self):
        check(self.token_dim >= 1, "memory.token_dim", f"expected >= 1, got {self.token_dim}")
        check(self.max_tokens >= 1, "memory.max_tokens", f"N_max must be >= 1, got {self.max_tokens}")
        check(self.heads >= 1, "memory.heads", f"expected >= 1, got {self.heads}")
        check(self.attn_dim >= self.heads and self.attn_dim % self.heads == 0, "memory.attn_dim",
              f"expected a multiple of memory.heads={self.heads}, got {self.attn_dim}")
        check(self.gate_hidden >= 1, "memory.gate_hidden", f"expected >= 1, got {self.gate_hidden}")
        check(0.0 < self.write_threshold < 1.0, "memory.write_threshold", f"eta must be in (0, 1), got {self.write_threshold}")
        check(self.teacher_warmup_steps >= 0, "memory.teacher_warmup_steps", f"expected >= 0, got {self.teacher_warmup_steps}")
        check(self.fixed_point_iters >= 0, "memory.fixed_point_iters", f"expected >= 0, got {self.fixed_point_iters}")
        check(self.fixed_point_tol >= 0, "memory.fixed_point_tol", f"expected >= 0, got {self.fixed_point_tol}")
        check(self.grad_unroll >= 1, "memory.grad_unroll", f"expected >= 1, got {self.grad_unroll}")
        check(self.spatial_read >= 0, "memory.spatial_read", f"expected >= 0 (0 = off), got {self.spatial_read}")
        check(self.token_recon >= 0, "memory.token_recon", f"expected a loss weight >= 0 (0 = off), got {self.token_recon}")


PRESETS = {
    "tiny": MemoryConfig(token_dim=16, max_tokens=4, heads=2, attn_dim=16, gate_hidden=32, teacher_warmup_steps=2,
                         fixed_point_iters=8),
    # cpu: max_tokens=16: the cpu skills preset writes ~1 token per 4.4 steps, so 16 slots keep the raw tokens of a
    # ~70-step episode (put_back_block) before the oldest (the cue) is folded into the summary mean.
    # fixed_point_iters=4: flags settle in ~3 passes; 16 made each post-warmup step ~2x slower on 2 cores.
    "cpu": MemoryConfig(token_dim=64, max_tokens=16, heads=2, attn_dim=64, gate_hidden=64, teacher_warmup_steps=500,
                        fixed_point_iters=4),
    # paper: 64-step windows (a 4B planner cannot take whole episodes), the bank carried across an episode's windows
    "paper": MemoryConfig(token_dim=256, max_tokens=16, heads=8, attn_dim=256, gate_hidden=256, teacher_warmup_steps=5000,
                          carry_across_windows=True),
}
