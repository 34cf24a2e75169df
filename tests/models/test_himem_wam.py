"""HiMemWAM (Stage III model): parallel == sequential, causality, write gating, no-memory ablation, gradients."""

import pytest
import torch

from himem import constants as C
from himem.errors import DataError
from himem.testing.standins import fit, make_batch, make_model, tiny_cfg


def visible_memory(model, std=0.5):
    """W_m starts at zero (x~ = x at the start of Stage III); make memory matter for the tests."""
    torch.nn.init.normal_(model.memory.w_m.weight, std=std)
    return model


def assert_outputs_equal(p, s, atol=1e-5, step=None):
    """Parallel == sequential; ``step`` (B, W): compare per-step outputs on the steps inside the episode only (the real
    encoder skips padded frames in the parallel pass, the step-by-step reference encodes them)."""
    sel = (lambda t: t) if step is None else (lambda t: t[step])
    torch.testing.assert_close(sel(p.act.actions), sel(s.act.actions), atol=atol, rtol=1e-4)
    torch.testing.assert_close(sel(p.x_tilde), sel(s.x_tilde), atol=atol, rtol=1e-4)
    torch.testing.assert_close(sel(p.z_l), sel(s.z_l), atol=atol, rtol=1e-4)
    torch.testing.assert_close(sel(p.write_logit), sel(s.write_logit), atol=atol, rtol=1e-4)
    assert torch.equal(p.written, s.written)
    assert torch.equal(p.bank_size, s.bank_size)


@pytest.mark.parametrize("n_max", [3, 32])
def test_teacher_forced_parallel_equals_sequential(n_max):
    cfg = tiny_cfg(max_tokens=n_max)
    m = visible_memory(make_model(cfg)).eval()
    b = make_batch(cfg, B=2, L=28, valid=[28, 17], boundary_every=2)
    with torch.no_grad():
        p, tg, _ = m.run_parallel(b, teacher=True)
        s, _ = m.run_sequential(b, teacher=True)
    assert_outputs_equal(p, s)
    if n_max == 3:
        assert int(p.bank_size.max()) == 3 and int((p.written.long().sum(1)).max()) > 3  # compression happened
    lp, _ = m.loss(p, tg)
    ls, _ = m.loss(s, tg)
    torch.testing.assert_close(lp, ls, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("time_tag", [False, True])
def test_after_warmup_fixed_point_equals_sequential(time_tag):
    cfg = tiny_cfg(max_tokens=3, fixed_point_iters=40, time_tag=time_tag)
    m = visible_memory(make_model(cfg, seed=1))
    if time_tag:  # W_tau starts at zero; keys of their own make the write steps matter (the batch's timestep is used)
        torch.nn.init.normal_(m.memory.time_key.weight, std=1.0)
    m.memory.write_gate[-1].bias.data.fill_(0.3)  # about half the steps write
    m.eval()
    b = make_batch(cfg, B=2, L=24, valid=[24, 15])
    with torch.no_grad():
        p, _, stats = m.run_parallel(b, teacher=False)
        s, _ = m.run_sequential(b, teacher=False)
    assert stats["mem/unconverged"].item() == 0.0
    assert 0 < int(p.written.sum()) < p.written.numel()
    assert_outputs_equal(p, s)
    # writes come from the model's own gate: alpha^w > eta, and never on padding
    step = b[C.IN_EPISODE_MASK][:, : p.written.shape[1]]
    assert torch.equal(p.written, (torch.sigmoid(p.write_logit) > cfg.memory.write_threshold) & step)


def test_bank_grows_only_when_write_gate_exceeds_threshold_and_never_past_budget():
    cfg = tiny_cfg(max_tokens=4)
    m = visible_memory(make_model(cfg, seed=2)).eval()
    m.memory.write_gate[-1].bias.data.fill_(0.5)
    b = make_batch(cfg, B=3, L=60 + cfg.data.chunk - 1)
    tg = m._targets(b)
    state = m.init_state(3)
    prev = torch.zeros(3, dtype=torch.long)
    grew_any = False
    with torch.no_grad():
        for t in range(60):
            obs = {k: (v[:, t : t + 1] if torch.is_tensor(v) else v) for k, v in tg["obs"].items()}
            out = m.step(obs, state)
            alpha_w = torch.sigmoid(out.write_logit[:, 0])
            grew = state.count - prev
            assert torch.equal(grew > 0, (alpha_w > cfg.memory.write_threshold) & (prev < 4))
            assert int(state.count.max()) <= 4
            grew_any |= bool((grew > 0).any())
            prev = state.count.clone()
    assert grew_any and int(state.evicted.max()) > 0
    assert len(state.alpha_w_log) == 60 and len(state.write_log) == 60


@pytest.mark.parametrize("teacher", [True, False])
def test_causality_future_frames_never_change_earlier_outputs(teacher):
    cfg = tiny_cfg(max_tokens=3)
    m = visible_memory(make_model(cfg, seed=3)).eval()
    m.memory.write_gate[-1].bias.data.fill_(0.3)
    b = make_batch(cfg, L=24)
    t0 = 9
    b2 = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in b.items()}
    b2[C.OBS_IMAGES][:, t0 + 1 :] = torch.rand_like(b2[C.OBS_IMAGES][:, t0 + 1 :])
    b2[C.OBS_PROPRIO][:, t0 + 1 :] += 5.0
    with torch.no_grad():
        p1, _, _ = m.run_parallel(b, teacher=teacher)
        p2, _, _ = m.run_parallel(b2, teacher=teacher)
    torch.testing.assert_close(p1.act.actions[:, : t0 + 1], p2.act.actions[:, : t0 + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(p1.act.actions[:, t0 + 1 :], p2.act.actions[:, t0 + 1 :])


def test_no_memory_ablation_is_the_same_model_without_the_bank():
    full = make_model(tiny_cfg())
    abl = make_model(tiny_cfg(enabled=False))
    assert abl.memory is None
    names_full = {n for n, _ in full.named_parameters() if not n.startswith("memory.")}
    assert names_full == {n for n, _ in abl.named_parameters()}
    b = make_batch(abl.cfg)
    out, _, _ = abl.run_parallel(b)
    assert torch.equal(out.c_m, torch.zeros_like(out.c_m)) and torch.equal(out.x_tilde, out.x)
    loss, metrics = abl(b)
    assert torch.isfinite(loss) and "loss/gate" not in metrics and metrics["mem/teacher"].item() == 0.0
    s, _ = abl.run_sequential(b)
    torch.testing.assert_close(out.act.actions, s.act.actions, atol=1e-5, rtol=1e-5)


def test_warmup_switch_and_gradients_reach_memory():
    cfg = tiny_cfg(max_tokens=3, teacher_warmup_steps=2, grad_unroll=2)
    m = visible_memory(make_model(cfg))
    b = make_batch(cfg, L=20)
    m.on_step(0)
    loss, metrics = m(b)
    assert metrics["mem/teacher"].item() == 1.0
    loss.backward()
    for name in ("encoder.img.weight", "memory.k.weight", "memory.v.weight", "memory.token_net.0.weight",
                 "memory.write_gate.0.weight", "memory.read_gate.0.weight", "action_decoder.head.weight"):
        g = dict(m.named_parameters())[name].grad
        assert g is not None and g.abs().sum() > 0, name
    m.zero_grad()
    m.memory.write_gate[-1].bias.data.fill_(0.3)
    m.on_step(2)
    loss, metrics = m(b)
    assert metrics["mem/teacher"].item() == 0.0 and "mem/fixed_point_iters" in metrics
    loss.backward()
    g = m.memory.token_net[0].weight.grad  # Gamma_psi learns after warmup through the unrolled pass
    assert g is not None and g.abs().sum() > 0


@pytest.mark.parametrize("decoder", ["deterministic", "gmm"])
def test_loss_falls_on_a_tiny_problem(decoder):
    cfg = tiny_cfg(decoder={"kind": decoder}, teacher_warmup_steps=1000)
    m = make_model(cfg)
    b = make_batch(cfg, B=2, L=16)
    losses = fit(m, b, 40, "loss/act")
    assert losses[-1] < 0.5 * losses[0] if decoder == "deterministic" else losses[-1] < losses[0] - 1.0


def test_action_loss_ignores_unlabelled_and_padded_steps():
    cfg = tiny_cfg()
    m = make_model(cfg).eval()
    b = make_batch(cfg, B=2, L=16, valid=[16, 10])
    with torch.no_grad():
        _, m1 = m(b)
        b[C.ACTIONS][1, 10:] = 100.0  # padding
        b[C.ACTIONS][0, 1] = 100.0  # unlabelled step
        _, m2 = m(b)
    torch.testing.assert_close(m1["loss/act"], m2["loss/act"])


def test_missing_source_is_a_clear_error():
    cfg = tiny_cfg()
    m = make_model(cfg)
    b = make_batch(cfg)
    del b[C.LATENT_L]
    with pytest.raises(DataError, match="latent.low"):
        m(b)


@pytest.mark.parametrize(("obs_tokens", "spatial_read", "source"),
                         [(False, 0, "stage"), (True, 0, "stage"), (False, 2, "stage"), (False, 2, "pixels")])
def test_with_the_stage2_modules_parallel_equals_sequential_and_is_causal(obs_tokens, spatial_read, source):
    pytest.importorskip("himem.models.encoder")
    pytest.importorskip("himem.models.planner")
    pytest.importorskip("himem.models.executor")
    import dataclasses

    from himem.models.himem_wam import HiMemWAM, ModelSpec

    cfg = tiny_cfg(max_tokens=3, spatial_read=spatial_read, fixed_point_iters=40)
    cfg.policy = dataclasses.replace(cfg.policy, planner_obs_tokens=obs_tokens, spatial_source=source)
    spec = ModelSpec(proprio_dim=3, action_dim=2, latent_dim=cfg.tokenizer.latent_dim, skill_dim=cfg.skills.skill_dim)
    torch.manual_seed(0)
    m = visible_memory(HiMemWAM(cfg, spec)).eval()  # default_submodules: the real encoder / planner / executor
    if spatial_read:  # the readout starts at zero (x~ unchanged); make it matter for the equivalence checks
        torch.nn.init.normal_(m.spatial_read.out.weight, std=0.5)
    b = make_batch(cfg, B=2, L=20, valid=[20, 13], boundary_every=2)
    with torch.no_grad():
        for teacher in (True, False):
            p, tg, stats = m.run_parallel(b, teacher=teacher)
            s, _ = m.run_sequential(b, teacher=teacher)
            assert stats.get("mem/unconverged", torch.tensor(0.0)).item() == 0.0
            assert_outputs_equal(p, s, atol=1e-4, step=tg["step"])
            torch.testing.assert_close(m.loss(p, tg)[0], m.loss(s, tg)[0], atol=1e-4, rtol=1e-4)  # padding never counts
        b2 = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in b.items()}
        b2[C.OBS_IMAGES][:, 8:] = torch.rand_like(b2[C.OBS_IMAGES][:, 8:])
        p2, _, _ = m.run_parallel(b2, teacher=False)
        p1, _, _ = m.run_parallel(b, teacher=False)
    torch.testing.assert_close(p1.act.actions[:, :8], p2.act.actions[:, :8], atol=1e-6, rtol=0)
    loss, _ = m.train()(b)
    loss.backward()
    assert torch.isfinite(loss) and m.encoder.vision is not None
    if spatial_read:  # c^m reaches the memory-conditioned spatial queries, and the loss reaches them
        assert m.spatial_read.query.query.weight.grad.abs().sum() > 0


# ---- memory.carry_across_windows: the bank carried across an episode's consecutive windows ----------------------------
def windows_of(batch: dict, W: int, K: int) -> list[dict]:
    """The consecutive windows (steps 0, W, 2W, ...) of whole-episode batch rows, as WindowDataset(starts="consecutive")
    cuts them: W decision steps plus K - 1 target steps each, padded past the episode's end."""
    L = batch[C.IN_EPISODE_MASK].shape[1]
    out = []
    for a in range(0, L - K + 1, W):
        win = {}
        for k, v in batch.items():
            if torch.is_tensor(v) and v.ndim >= 2 and v.shape[1] == L:
                v = v[:, a : a + W + K - 1]
                if v.shape[1] < W + K - 1:  # the last window: pad with masked (False / zero) steps
                    pad = torch.zeros(v.shape[0], W + K - 1 - v.shape[1], *v.shape[2:], dtype=v.dtype)
                    v = torch.cat([v, pad], 1)
            win[k] = v
        win[C.TIMESTEP] = torch.arange(a, a + W + K - 1).repeat(batch[C.IN_EPISODE_MASK].shape[0], 1)
        out.append(win)
    return out


@pytest.mark.parametrize("teacher", [True, False])
def test_windows_with_the_carried_bank_equal_the_whole_episode_step_by_step(teacher):
    """Training windows that carry the bank give what the deployed step-by-step pass gives over the whole episode."""
    cfg = tiny_cfg(max_tokens=3, fixed_point_iters=40)
    m = visible_memory(make_model(cfg, seed=1))
    m.memory.write_gate[-1].bias.data.fill_(0.3)
    m.eval()
    K, W = cfg.data.chunk, 8
    b = make_batch(cfg, B=2, L=3 * W + K - 1, valid=[3 * W + K - 1, 2 * W + 3], boundary_every=2)
    with torch.no_grad():
        seq, tg = m.run_sequential(b, teacher=teacher)
        state, parts = m.init_state(2), []
        for win in windows_of(b, W, K):
            p, _, stats = m.run_parallel(win, teacher=teacher, init=state)
            assert stats.get("mem/unconverged", torch.tensor(0.0)).item() == 0.0
            parts.append(p)
            state = p.bank
    cat = {f: torch.cat([getattr(p, f) for p in parts], 1)[:, : tg["W"]] for f in ("x_tilde", "write_logit", "written", "bank_size")}
    acts = torch.cat([p.act.actions for p in parts], 1)[:, : tg["W"]]
    step = tg["step"]
    torch.testing.assert_close(acts[step], seq.act.actions[step], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(cat["x_tilde"][step], seq.x_tilde[step], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(cat["write_logit"][step], seq.write_logit[step], atol=1e-5, rtol=1e-4)
    assert torch.equal(cat["written"], seq.written) and torch.equal(cat["bank_size"][step], seq.bank_size[step])
    assert int(seq.bank_size.max()) == 3 and int(seq.bank.evicted.max()) > 0  # compressed, across windows
    torch.testing.assert_close(state.tokens, seq.bank.tokens, atol=1e-5, rtol=1e-4)
    assert torch.equal(state.count, seq.bank.count) and torch.equal(state.evicted, seq.bank.evicted)


@pytest.mark.parametrize("teacher", [True, False])
def test_causality_with_the_carried_bank(teacher):
    """Frames after t0 (in the second window) never change the actions at or before t0, in either window."""
    cfg = tiny_cfg(max_tokens=3)
    m = visible_memory(make_model(cfg, seed=3)).eval()
    m.memory.write_gate[-1].bias.data.fill_(0.3)
    K, W, t0 = cfg.data.chunk, 8, 11
    b = make_batch(cfg, L=2 * W + K - 1)
    b2 = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in b.items()}
    b2[C.OBS_IMAGES][:, t0 + 1 :] = torch.rand_like(b2[C.OBS_IMAGES][:, t0 + 1 :])
    b2[C.OBS_PROPRIO][:, t0 + 1 :] += 5.0

    def actions(batch):
        state, acts = m.init_state(2), []
        for win in windows_of(batch, W, K):
            p, _, _ = m.run_parallel(win, teacher=teacher, init=state)
            acts.append(p.act.actions)
            state = p.bank
        return torch.cat(acts, 1)

    with torch.no_grad():
        a1, a2 = actions(b), actions(b2)
    torch.testing.assert_close(a1[:, : t0 + 1], a2[:, : t0 + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(a1[:, t0 + 1 :], a2[:, t0 + 1 :])


def test_training_forward_carries_the_bank_per_row_and_refuses_a_broken_stream():
    cfg = tiny_cfg(max_tokens=4, carry_across_windows=True, teacher_warmup_steps=100)
    m = make_model(cfg)
    assert m.carry is not None and make_model(tiny_cfg()).carry is None  # off by default: empty bank per window
    K, W = cfg.data.chunk, 8
    b = make_batch(cfg, B=2, L=3 * W + K - 1, boundary_every=2)
    w0, w1, w2 = windows_of(b, W, K)
    m.train()
    m(w0)
    assert m.carry.state.count.tolist() == [4, 4] and m.carry.next_start.tolist() == [W, W]  # 4 of 4 writes, 8 steps
    _, met1 = m(w1)
    assert met1["mem/bank_size"].item() == 4.0  # the second window reads the full bank from its first step
    # row 1 starts a new episode (step 0), row 0 goes on: row 1 is emptied, row 0 keeps its bank
    mixed = {k: (v.clone() if torch.is_tensor(v) else list(v) if isinstance(v, list) else v) for k, v in w2.items()}
    for k, v in w0.items():
        if torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == 2:
            mixed[k][1] = v[1]
    mixed[C.EPISODE_INDEX] = torch.tensor([0, 7])
    init = m.carry.start(mixed, m.memory)
    assert init.count.tolist() == [4, 0]
    # a row that neither goes on nor starts an episode: the batches are not streams
    with pytest.raises(DataError, match="carry_across_windows"):
        m(w2 | {C.EPISODE_INDEX: torch.tensor([0, 5])})
    # evaluation passes (model.eval()) start every window empty and leave the carried banks alone
    m.eval()
    before = m.carry.state_dict()
    with torch.no_grad():
        _, met_eval = m(w1)
    assert met_eval["mem/bank_size"].item() < 4.0 and all(torch.equal(v, m.carry.state_dict()[k]) for k, v in before.items())
    # the carried banks round-trip through carry_state / load_carry_state (the Trainer's checkpoints)
    m2 = make_model(cfg)
    m2.load_carry_state(m.carry_state())
    assert all(torch.equal(v, m2.carry_state()[k]) for k, v in m.carry_state().items())
    m2.load_carry_state({})
    assert m2.carry_state() == {}
