"""Subgoal targets (subgoal.events): gripper events, next-event positions, the head in L_ft."""

import pytest
import torch

from himem import constants as C
from himem.errors import ConfigError
from himem.models.subgoal import gripper_events, subgoal_targets
from himem.testing.standins import fit, make_batch, make_model, tiny_cfg


def test_gripper_events_are_command_switches_inside_the_valid_steps():
    grip = torch.tensor([[-1, -1, 1, 1, 1, -1, -1, 1.0], [0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]]).unsqueeze(-1)
    valid = torch.ones(2, 8, dtype=torch.bool)
    valid[0, 7] = False  # the last switch lies in padding
    ev = gripper_events(grip, valid)
    assert ev[0].nonzero().flatten().tolist() == [2, 5]
    assert not ev[1].any()  # a constant command has no events
    # a continuous command: small wiggles are not events, a jump across half the range is
    g = torch.tensor([[0.0, 0.05, 0.02, 0.9, 0.95, 1.0, 0.1]]).unsqueeze(-1)
    assert gripper_events(g, torch.ones(1, 7, dtype=torch.bool))[0].nonzero().flatten().tolist() == [3, 6]
    # two arms: an event when either gripper switches
    two = torch.stack([grip[0, :, 0], torch.tensor([1, 1, 1, -1, -1, -1, -1, -1.0])], -1)[None]
    assert gripper_events(two, torch.ones(1, 8, dtype=torch.bool))[0].nonzero().flatten().tolist() == [2, 3, 5, 7]


def test_subgoal_targets_match_a_loop_reference():
    g = torch.Generator().manual_seed(0)
    B, L, W, J, P = 3, 30, 24, 3, 2
    events = torch.rand(B, L, generator=g) < 0.15
    events[:, 0] = False
    pos = torch.randn(B, L, P, generator=g)
    tgt, mask = subgoal_targets(events, pos, W, J)
    assert tgt.shape == (B, W, J, P) and mask.shape == (B, W, J)
    for b in range(B):
        steps = events[b].nonzero().flatten().tolist()
        for t in range(W):
            after = [s for s in steps if s > t]
            for j in range(J):
                assert bool(mask[b, t, j]) == (j < len(after))
                if j < len(after):
                    torch.testing.assert_close(tgt[b, t, j], pos[b, after[j]])


def _cfg(**kw):
    return tiny_cfg(subgoal={"events": 2, "gripper_dims": [1], "position_dims": [0, 1, 2]}, **kw)


def _batch(cfg, **kw):
    b = make_batch(cfg, **kw)
    L = b[C.IN_EPISODE_MASK].shape[1]
    b[C.ACTIONS][..., 1] = torch.where((torch.arange(L) // 5) % 2 == 0, -1.0, 1.0)  # grasp / release every 5 steps
    return b


def _assert_head_loss_reaches_memory_and_encoder(m, b, head, key):
    """The head's loss alone (targets ``key``) reaches the head, the read path, the written tokens and the encoder."""
    out, tg, _ = m.run_parallel(b)
    loss = ((getattr(m, head)(out.x_tilde) - tg[key]).pow(2).mean(-1) * tg[f"{key}_mask"]).sum()
    loss.backward()
    named = dict(m.named_parameters())
    for name in (f"{head}.net.0.weight", "memory.w_m.weight", "memory.token_net.0.weight", "encoder.img.weight"):
        assert named[name].grad is not None and named[name].grad.abs().sum() > 0, name


def test_subgoal_loss_falls_and_reaches_the_memory_and_the_encoder():
    cfg = _cfg(teacher_warmup_steps=1000)
    m = make_model(cfg)
    torch.nn.init.normal_(m.memory.w_m.weight, std=0.5)
    b = _batch(cfg, B=2, L=24)
    _, metrics = m(b)
    assert "loss/subgoal" in metrics and metrics["loss/subgoal"] > 0
    _assert_head_loss_reaches_memory_and_encoder(m, b, "subgoal", "sub")
    losses = fit(m, b, 40, "loss/subgoal")
    assert losses[-1] < 0.5 * losses[0]


def test_subgoal_off_is_the_papers_loss_and_bad_dims_are_config_errors():
    m = make_model(tiny_cfg())
    assert m.subgoal is None and "loss/subgoal" not in m(make_batch(tiny_cfg()))[1]
    with pytest.raises(ConfigError, match="subgoal.gripper_dims"):
        make_model(tiny_cfg(subgoal={"events": 1, "gripper_dims": [5]}))  # the stand-in store has 2 action dims
    with pytest.raises(ConfigError, match="subgoal.position_dims"):
        make_model(tiny_cfg(subgoal={"events": 1, "gripper_dims": [1], "position_dims": [0, 3]}))  # 3 proprio dims


def test_no_memory_ablation_gets_the_same_subgoal_loss():
    cfg = _cfg()
    cfg.memory = type(cfg.memory)(**{**vars(cfg.memory), "enabled": False})
    m = make_model(cfg)
    _, metrics = m(_batch(cfg))
    assert m.memory is None and metrics["loss/subgoal"] > 0


def test_horizon_targets_match_a_loop_reference():
    """subgoal.horizons: the position h steps ahead; the episode's last one past its end; masked past the window's end."""
    from himem.models.subgoal import horizon_targets

    g = torch.Generator().manual_seed(0)
    B, L, W, P = 3, 20, 16, 2
    pos = torch.randn(B, L, P, generator=g)
    valid = torch.ones(B, L, dtype=torch.bool)
    valid[1, 12:] = False  # row 1's episode ends at step 11, inside the window; rows 0 and 2 go on past it
    hs = [1, 4, 9]
    tgt, mask = horizon_targets(pos, valid, W, hs)
    assert tgt.shape == (B, W, 3, P) and mask.shape == (B, W, 3)
    for b in range(B):
        last = int(valid[b].nonzero().max())
        for t in range(W):
            for j, h in enumerate(hs):
                if not valid[b, t]:
                    assert not mask[b, t, j]
                elif t + h <= last:
                    assert mask[b, t, j]
                    torch.testing.assert_close(tgt[b, t, j], pos[b, t + h])
                elif b == 1:  # the episode ended: the arm stays at its last step
                    assert mask[b, t, j]
                    torch.testing.assert_close(tgt[b, t, j], pos[b, last])
                else:  # the window ends before t + h: unknown
                    assert not mask[b, t, j]


def test_horizon_loss_falls_and_reaches_the_memory_without_gripper_events():
    cfg = tiny_cfg(teacher_warmup_steps=1000, subgoal={"events": 0, "horizons": [2, 5], "position_dims": [0, 1, 2]})
    m = make_model(cfg)
    torch.nn.init.normal_(m.memory.w_m.weight, std=0.5)
    assert m.subgoal is None and m.subgoal_horizon is not None
    b = make_batch(cfg, B=2, L=24)
    _, metrics = m(b)
    assert metrics["loss/subgoal_horizon"] > 0 and "loss/subgoal" not in metrics
    _assert_head_loss_reaches_memory_and_encoder(m, b, "subgoal_horizon", "sub_h")
    losses = fit(m, b, 80, "loss/subgoal_horizon")
    assert losses[-1] < 0.5 * losses[0]
    with pytest.raises(ConfigError, match="subgoal.horizons"):
        tiny_cfg(subgoal={"horizons": [0, 4]})


def test_time_to_go_targets_count_the_steps_left():
    from himem.models.subgoal import time_to_go_targets

    L, W = 10, 8
    timestep = torch.arange(L).repeat(2, 1) + torch.tensor([[0], [30]])  # row 1: a window from step 30 of its episode
    length = torch.tensor([6, 40])
    valid = torch.arange(L)[None] < torch.tensor([[6], [10]])
    tgt, mask = time_to_go_targets(timestep, length, valid, W)
    assert tgt.shape == mask.shape == (2, W)
    torch.testing.assert_close(tgt[0, :6], torch.log1p(torch.tensor([5.0, 4, 3, 2, 1, 0])))
    torch.testing.assert_close(tgt[1], torch.log1p(torch.arange(9.0, 1.0, -1)))
    assert mask[0].tolist() == [True] * 6 + [False] * 2 and bool(mask[1].all())


def test_time_to_go_loss_falls_and_reaches_the_memory_and_the_encoder():
    cfg = tiny_cfg(teacher_warmup_steps=1000, subgoal={"events": 0, "time_to_go": True})
    m = make_model(cfg)
    torch.nn.init.normal_(m.memory.w_m.weight, std=0.5)
    assert m.subgoal is None and m.subgoal_horizon is None and m.subgoal_ttg is not None
    b = make_batch(cfg, B=2, L=24, valid=[24, 15])
    _, metrics = m(b)
    assert metrics["loss/time_to_go"] > 0 and "loss/subgoal" not in metrics
    _assert_head_loss_reaches_memory_and_encoder(m, b, "subgoal_ttg", "ttg")
    losses = fit(m, b, 80, "loss/time_to_go")
    assert losses[-1] < 0.5 * losses[0]
    assert make_model(tiny_cfg()).subgoal_ttg is None  # off by default
