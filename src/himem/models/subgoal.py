"""Subgoal head: x~_t predicts where the gripper will be at its next J gripper events (our addition to L_ft).

A *gripper event* is a step where the gripper command switches (a grasp or a release). The subgoal targets of
decision step t are the end-effector positions at the first J events strictly after t:

    s_j(t)   = the j-th event step > t                        (j = 0 .. J-1)
    g_{t,j}  = p_{s_j(t)}[position dims]                      (normalized proprio units)
    L_sub    = masked mean_{t, j} || G(x~_t)_j - g_{t,j} ||^2  (masked where fewer than j+1 events follow t)

Why (docs/stage3.md, "Subgoal targets"): the action loss tells a policy where it is going only on the few steps
where it moves toward the goal, and after the first of them the motion itself gives the goal away (the copycat
problem). The subgoal target asks *every* step before a grasp where that grasp will be: while a memory task's cue
is visible, the answer is a function of the cue (a Markov grounding problem), and once it is hidden, of the memory
(the head reads x~, so L_sub reaches the read path, the written tokens and the encoder at the write step). The
targets come from the demonstrations' own proprio and actions (any dataset with a gripper command), no labels.

Events are found by index arithmetic (no loops over time): an event at s when some gripper dim changes by more
than half its range over the window.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from himem import constants as C
from himem.config.subgoal import SubgoalConfig
from himem.errors import ConfigError


def gripper_events(grip: Tensor, valid: Tensor) -> Tensor:
    """(B, L, G) gripper commands, (B, L) valid steps -> (B, L) bool: the command switches at s (vs s - 1).

    A switch is a change of more than half the command's range over the valid steps of the window (per dim; a dim
    that never changes has no events). Step 0 and steps whose predecessor is invalid are never events.
    """
    v = valid.unsqueeze(-1)  # (B, L, 1)
    big = torch.finfo(grip.dtype).max
    hi = torch.where(v, grip, grip.new_full((), -big)).amax(1, keepdim=True)  # (B, 1, G)
    lo = torch.where(v, grip, grip.new_full((), big)).amin(1, keepdim=True)
    rng = (hi - lo).clamp(min=0)  # (B, 1, G); 0 where no valid step or a constant command
    step = (grip[:, 1:] - grip[:, :-1]).abs()  # (B, L-1, G)
    ev = ((step > 0.5 * rng) & (rng > 1e-6)).any(-1) & valid[:, 1:] & valid[:, :-1]  # (B, L-1)
    return torch.cat([torch.zeros_like(ev[:, :1]), ev], dim=1)  # (B, L)


def subgoal_targets(events: Tensor, position: Tensor, W: int, J: int) -> tuple[Tensor, Tensor]:
    """Positions at the next J events after each decision step.

    events (B, L) bool, position (B, L, P) -> targets (B, W, J, P), mask (B, W, J) (the j-th event after t exists).
    """
    B, L = events.shape
    ev = events.long()
    count = ev.cumsum(1)  # (B, L): events at steps <= t
    rank = (count - 1).clamp(min=0)  # rank of the event at s among the window's events (where events[s])
    steps = torch.arange(L, device=events.device).expand(B, L)
    table = torch.full((B, L + 1), L, dtype=torch.long, device=events.device)  # rank -> event step (L = none)
    table.scatter_(1, torch.where(events, rank, torch.full_like(rank, L)), torch.where(events, steps, torch.full_like(steps, L)))
    table[:, L] = L  # the dump slot of non-events
    want = count[:, :W, None] + torch.arange(J, device=events.device)  # (B, W, J): rank of the j-th event after t
    idx = table.gather(1, want.clamp(max=L).reshape(B, -1)).reshape(B, W, J)  # (B, W, J) event step or L
    mask = idx < L
    pos = torch.cat([position, position[:, :1]], dim=1)  # (B, L+1, P): a harmless row for idx = L
    tgt = pos.gather(1, idx.reshape(B, -1, 1).expand(-1, -1, position.shape[-1])).reshape(B, W, J, -1)
    return tgt, mask


def horizon_targets(position: Tensor, valid: Tensor, W: int, horizons: list[int]) -> tuple[Tensor, Tensor]:
    """Positions h steps after each decision step (``subgoal.horizons``).

    position (B, L, P), valid (B, L) (the steps inside the episode, a prefix of the window) -> targets (B, W, H, P),
    mask (B, W, H). Where t + h is past the episode's last step the target is that last step (the arm stays where the
    episode ended); where it is past the window's end while the episode goes on, the target is unknown and masked.
    """
    B, L, _ = position.shape
    steps = torch.arange(L, device=position.device)
    last = torch.where(valid, steps, torch.zeros_like(steps)).amax(1)  # (B,) the episode's last step in the window
    ends_inside = ~valid[:, -1]  # (B,) the episode ends before the window does
    h = torch.as_tensor(horizons, device=position.device)  # (H,)
    idx = steps[:W, None] + h  # (W, H)
    past = idx[None] > last[:, None, None]  # (B, W, H)
    mask = valid[:, :W, None] & (~past | ends_inside[:, None, None])  # (B, W, H)
    idx = torch.minimum(idx[None], last[:, None, None])  # (B, W, H), <= last <= L - 1
    tgt = position.gather(1, idx.reshape(B, -1, 1).expand(-1, -1, position.shape[-1])).reshape(B, W, len(horizons), -1)
    return tgt, mask


def time_to_go_targets(timestep: Tensor, length: Tensor, valid: Tensor, W: int) -> tuple[Tensor, Tensor]:
    """log(1 + steps left in the episode) at each decision step (``subgoal.time_to_go``).

    timestep (B, L) long (the step's index in its episode), length (B,) (the episode's length), valid (B, L) -> targets
    (B, W), mask (B, W): the steps inside the episode. The last step has 0 steps left.
    """
    left = (length[:, None].to(timestep.dtype) - 1 - timestep[:, :W]).clamp(min=0)  # (B, W)
    return torch.log1p(left.float()), valid[:, :W]


def check_dims(scfg: SubgoalConfig, action_dim: int, proprio_dim: int) -> None:
    """subgoal.gripper_dims (with events) / position_dims must index the store's action / proprio vectors (a one-line
    ConfigError)."""
    checks = [("position_dims", scfg.position_dims, proprio_dim, "proprio")]
    if scfg.events > 0:
        checks.insert(0, ("gripper_dims", scfg.gripper_dims, action_dim, "action"))
    for name, dims, n, what in checks:
        if max(dims) >= n:
            raise ConfigError(f"subgoal.{name}: index {max(dims)} is out of range for the store's {n}-dim {what}; "
                              f"set subgoal.{name} to the {what} dims of the gripper command / end-effector position "
                              f"(or subgoal.events=0 subgoal.horizons=[])")


def batch_targets(batch: dict, scfg: SubgoalConfig, W: int, valid: Tensor) -> tuple[Tensor, Tensor]:
    """A window batch (ACTIONS, ACTIONS_MASK, OBS_PROPRIO over L steps) -> subgoal targets (B, W, J, P), mask (B, W, J)
    for its first W decision steps; ``valid`` (B, L) marks the steps inside the episode. Shared by Stage II and III."""
    actions, proprio = batch[C.ACTIONS], batch[C.OBS_PROPRIO]
    check_dims(scfg, actions.shape[-1], proprio.shape[-1])
    ev = gripper_events(actions[..., scfg.gripper_dims], batch[C.ACTIONS_MASK].bool() & valid)  # (B, L)
    tgt, mask = subgoal_targets(ev, proprio[..., scfg.position_dims].float(), W, scfg.events)
    return tgt, mask & valid[:, :W, None]


class SubgoalHead(nn.Module):
    """G: x~_t (D) -> J positions of P dims."""

    def __init__(self, state_dim: int, events: int, position_dim: int, hidden: int):
        super().__init__()
        self.events, self.position_dim = events, position_dim
        self.net = nn.Sequential(nn.Linear(state_dim, hidden), nn.GELU(), nn.Linear(hidden, events * position_dim))

    def forward(self, x_tilde: Tensor) -> Tensor:  # (B, T, D) -> (B, T, J, P)
        return self.net(x_tilde).unflatten(-1, (self.events, self.position_dim))
