"""The gated memory bank: retrieval, compression, parallel == sequential, gate loss."""

import pytest
import torch
import torch.nn.functional as F

from himem.config.decoder import DecoderConfig
from himem.config.memory import MemoryConfig
from himem.errors import ConfigError, DataError
from himem.models.memory import GatedMemory, gate_loss, masked_mean_pool

D, DH, DL, DM = 16, 4, 6, 8


def make(n_max=4, seed=0, null_slot=False, time_tag=False):
    torch.manual_seed(seed)
    cfg = MemoryConfig(token_dim=DM, max_tokens=n_max, heads=2, attn_dim=8, gate_hidden=16, null_slot=null_slot,
                       time_tag=time_tag)
    m = GatedMemory(cfg, D, DH, DL)
    torch.nn.init.normal_(m.w_m.weight, std=0.3)  # W_m starts at 0; make the read visible in x~
    if null_slot:
        torch.nn.init.normal_(m.null_key, std=1.0)  # starts at 0; a key of its own makes the test see it
    if time_tag:
        torch.nn.init.normal_(m.time_key.weight, std=1.0)  # starts at 0; tags of their own make the test see them
    return m


def steps_of(x):
    return torch.arange(x.shape[1]).expand(x.shape[:2])


def run_sequential(m, x, g, w):
    st = m.init_state(x.shape[0])
    reads, sizes = [], []
    for t in range(x.shape[1]):
        r = m.read_step(x[:, t], st)
        reads.append(r)
        m.write_step(st, g[:, t], w[:, t], alpha_r=r.alpha_r)
        sizes.append(st.count.clone())
    stack = lambda name: torch.stack([getattr(r, name) for r in reads], 1)
    return {k: stack(k) for k in ("c_m", "alpha_r", "x_tilde", "bank_size")}, st, torch.stack(sizes, 1)


@pytest.mark.parametrize("null_slot", [False, True])
def test_empty_bank_reads_zero(null_slot):
    m = make(null_slot=null_slot)
    x = torch.randn(3, 7, D)
    r = m.read_parallel(x, torch.randn(3, 7, DM), torch.zeros(3, 7, dtype=torch.bool))
    assert torch.equal(r.c_m, torch.zeros_like(r.c_m))
    assert torch.equal(r.x_tilde, x)
    assert torch.equal(r.bank_size, torch.zeros(3, 7, dtype=torch.long))
    st = m.init_state(3)
    rs = m.read_step(x[:, 0], st)
    assert torch.equal(rs.c_m, torch.zeros(3, D)) and torch.equal(rs.x_tilde, x[:, 0])
    # the very first step never sees anything, even when it writes
    r = m.read_parallel(x, torch.randn(3, 7, DM), torch.ones(3, 7, dtype=torch.bool))
    assert torch.equal(r.c_m[:, 0], torch.zeros(3, D)) and r.c_m[:, 1].abs().sum() > 0


@pytest.mark.parametrize("null_slot,time_tag", [(False, False), (True, False), (False, True)])
@pytest.mark.parametrize("n_max", [1, 2, 4, 64])
def test_parallel_equals_sequential_with_compression(n_max, null_slot, time_tag):
    m = make(n_max, seed=n_max, null_slot=null_slot, time_tag=time_tag)
    B, T = 3, 40
    x, g = torch.randn(B, T, D), torch.randn(B, T, DM)
    w = torch.rand(B, T, generator=torch.Generator().manual_seed(1)) < 0.5
    w[2] = False  # one episode never writes
    par = m.read_parallel(x, g, w, steps=steps_of(x))
    seq, _, sizes = run_sequential(m, x, g, w)
    for k in ("c_m", "alpha_r", "x_tilde"):
        torch.testing.assert_close(par.__dict__[k], seq[k], atol=1e-5, rtol=1e-5)
    assert torch.equal(par.bank_size, seq["bank_size"])
    n_writes = w.long().cumsum(1) - w.long()
    assert torch.equal(par.bank_size, n_writes.clamp(max=n_max))  # |M_t| = min(writes before t, N_max)
    assert int(sizes.max()) <= n_max


@pytest.mark.parametrize("null_slot,time_tag", [(False, False), (True, False), (False, True)])
@pytest.mark.parametrize("n_max", [1, 3, 64])
def test_windows_read_from_the_carried_bank_as_the_whole_sequence_does(n_max, null_slot, time_tag):
    """memory.carry_across_windows: three windows, each starting from the bank the previous one ended with (state_after),
    read what one pass over the whole sequence reads, and end with the bank the step-by-step writes leave."""
    m = make(n_max, seed=n_max, null_slot=null_slot, time_tag=time_tag)
    B, T, W = 3, 30, 10
    x, g = torch.randn(B, T, D), torch.randn(B, T, DM)
    w = torch.rand(B, T, generator=torch.Generator().manual_seed(2)) < 0.5
    w[2, :W] = False  # one row writes nothing in its first window
    steps = torch.arange(T).expand(B, T)
    whole = m.read_parallel(x, g, w, steps=steps)
    _, seq_state, _ = run_sequential(m, x, g, w)
    state, reads = m.init_state(B), []
    for a in range(0, T, W):
        reads.append(m.read_parallel(x[:, a : a + W], g[:, a : a + W], w[:, a : a + W], init=state, steps=steps[:, a : a + W]))
        state = m.state_after(g[:, a : a + W], w[:, a : a + W], steps[:, a : a + W], init=state)
    for k in ("c_m", "alpha_r", "x_tilde"):
        torch.testing.assert_close(torch.cat([r.__dict__[k] for r in reads], 1), whole.__dict__[k], atol=1e-5, rtol=1e-5)
    assert torch.equal(torch.cat([r.bank_size for r in reads], 1), whole.bank_size)
    torch.testing.assert_close(state.tokens, seq_state.tokens, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(state.evicted_sum, seq_state.evicted_sum, atol=1e-5, rtol=1e-5)
    for k in ("count", "evicted", "slot_steps"):
        assert torch.equal(getattr(state, k), getattr(seq_state, k)), k
    assert state.step == seq_state.step == T
    if n_max < 64:
        assert int(state.evicted.min()) > 0  # the summary slot was carried (and folded into) across windows
    # a row whose episode ends starts its next window empty: keep_rows empties it, the others keep their banks
    kept = state.keep_rows(torch.tensor([True, False, True]))
    assert int(kept.count[1]) == 0 and int(kept.evicted[1]) == 0 and torch.equal(kept.tokens[1], torch.zeros_like(kept.tokens[1]))
    assert torch.equal(kept.tokens[0], state.tokens[0]) and torch.equal(kept.count[2], state.count[2])


def test_null_slot_lets_the_read_count_identical_tokens():
    """memory.null_slot: with k copies of one token in the bank, the paper's softmax read gives the same c^m for every
    k (a convex mix of equal values); with the null slot, |c^m| grows with k, so the read can tell 1 press from 4."""
    B, T = 1, 6
    x = torch.randn(1, 1, D).expand(B, T, D).contiguous()  # the same query at every step
    g = torch.randn(1, 1, DM).expand(B, T, DM).contiguous()  # the same token written at every step
    w = torch.ones(B, T, dtype=torch.bool)
    for null_slot in (False, True):
        m = make(n_max=8, null_slot=null_slot)
        c = m.read_parallel(x, g, w).c_m[0, 1:]  # (T-1, D): the bank holds 1, 2, ..., T-1 copies
        norms = c.norm(dim=-1)
        if null_slot:
            assert bool((norms[1:] > norms[:-1] + 1e-4).all()), norms  # strictly more retrieved with every copy
        else:
            torch.testing.assert_close(c, c[:1].expand_as(c))  # one copy reads as much as five


def test_time_tag_starts_as_the_paper_read_and_needs_the_steps():
    """memory.time_tag: W_tau starts at zero, so the first read is the untagged one; without steps it is a named error."""
    plain = make(n_max=8, seed=3)
    tagged = GatedMemory(MemoryConfig(token_dim=DM, max_tokens=8, heads=2, attn_dim=8, gate_hidden=16, time_tag=True), D, DH, DL)
    tagged.load_state_dict(plain.state_dict(), strict=False)
    x, g, w = torch.randn(2, 9, D), torch.randn(2, 9, DM), torch.ones(2, 9, dtype=torch.bool)
    torch.testing.assert_close(tagged.read_parallel(x, g, w, steps=steps_of(x)).c_m, plain.read_parallel(x, g, w).c_m)
    with pytest.raises(DataError, match="steps="):
        tagged.read_parallel(x, g, w)


def test_time_tag_lets_the_read_find_the_first_token_among_alike_ones():
    """A cue token written at step 0 among later tokens drawn from the same distribution: the read is trained to return
    the cue's value at the last step. Keys from the token alone cannot tell the cue from the others (the loss stays near
    the variance of a mix); with the write step in the key the read singles it out."""
    B, T = 32, 8
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 1, D, generator=gen).expand(B, T, D).contiguous()  # the same query everywhere
    w = torch.ones(B, T, dtype=torch.bool)
    proj = torch.randn(DM, D, generator=gen)  # the cue's value, as the read must return it
    final = {}
    for time_tag in (False, True):
        m = make(n_max=16, seed=1, time_tag=time_tag)
        if time_tag:
            torch.nn.init.zeros_(m.time_key.weight)  # as built: the read starts as the paper's
        opt = torch.optim.Adam(m.parameters(), lr=3e-2)
        for _ in range(120):
            g = torch.randn(B, T, DM, generator=gen)
            c = m.read_parallel(x, g, w, steps=steps_of(x)).c_m[:, -1]  # (B, D): the bank holds steps 0..T-2
            loss = (c - g[:, 0] @ proj).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        g = torch.randn(B, T, DM, generator=gen)  # held-out episodes
        with torch.no_grad():
            c = m.read_parallel(x, g, w, steps=steps_of(x)).c_m[:, -1]
        target = g[:, 0] @ proj
        final[time_tag] = float((c - target).pow(2).mean() / target.pow(2).mean())  # 1 = returns nothing of the cue
    assert final[True] < 0.1, final  # the tagged read returns the cue token
    assert final[False] > 0.5, final  # the untagged read cannot single it out


def test_bank_grows_only_on_writes_and_compresses_to_summary():
    m = make(n_max=3)
    T = 10
    g = torch.arange(1, T + 1, dtype=torch.float32)[None, :, None].repeat(1, 1, DM)  # token t = t+1 (all dims)
    w = torch.tensor([[1, 0, 1, 1, 0, 1, 1, 0, 0, 1]], dtype=torch.bool)
    st = m.init_state(1)
    prev = 0
    for t in range(T):
        m.write_step(st, g[:, t], w[:, t])
        c = int(st.count)
        assert c - prev == (1 if (w[0, t] and prev < 3) else 0)
        assert c <= 3
        prev = c
    written = [t for t in range(T) if w[0, t]]  # steps 0,2,3,5,6,9 -> tokens 1,3,4,6,7,10
    assert int(st.evicted) == len(written) - 2  # keep N_max - 1 = 2 raw tokens
    evicted_vals = [t + 1.0 for t in written[:-2]]
    torch.testing.assert_close(st.tokens[0, 0], torch.full((DM,), sum(evicted_vals) / len(evicted_vals)))
    torch.testing.assert_close(st.tokens[0, 1:, 0], torch.tensor([7.0, 10.0]))
    assert st.slot_steps[0].tolist() == [5, 6, 9]
    assert st.summary_mask()[0].tolist() == [True, False, False]
    assert [bool(v) for v in torch.cat(st.write_log)] == w[0].tolist()
    st.reset()
    assert int(st.count) == 0 and int(st.evicted) == 0 and st.step == 0 and not st.write_log
    assert torch.equal(st.tokens, torch.zeros_like(st.tokens))


def test_retrieval_gradients_reach_projections_and_tokens():
    m = make()
    x = torch.randn(2, 12, D)
    z_h, pooled = torch.randn(2, 12, DH), torch.randn(2, 12, DL)
    g = m.candidate(x, z_h, pooled)
    w = torch.ones(2, 12, dtype=torch.bool)
    r = m.read_parallel(x, g, w)
    r.x_tilde.pow(2).sum().backward()
    for name in ("q.weight", "k.weight", "v.weight", "w_m.weight", "read_gate.0.weight", "token_net.0.weight"):
        p = dict(m.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_gate_loss_terms():
    torch.manual_seed(0)
    logit, alpha_r = torch.randn(2, 6, requires_grad=True), torch.rand(2, 6, requires_grad=True)
    b = (torch.rand(2, 6) > 0.5).float()
    bmask = torch.ones(2, 6, dtype=torch.bool)
    bmask[1, 4:] = False
    smask = torch.ones(2, 6, dtype=torch.bool)
    smask[1, 5] = False
    # BCE term alone
    l, mt = gate_loss(logit, alpha_r, b, bmask, smask, 0.0, 0.0)
    ref = F.binary_cross_entropy(torch.sigmoid(logit)[bmask], b[bmask])
    torch.testing.assert_close(l, ref)
    # L1 read term alone (lambda_r) is the mean read gate over valid steps; gradient reaches alpha_r only
    l0, _ = gate_loss(logit, alpha_r, b, bmask, smask, 0.0, 0.0)
    l1, mt = gate_loss(logit, alpha_r, b, bmask, smask, 2.0, 0.0)
    torch.testing.assert_close(l1 - l0, 2.0 * alpha_r[smask].mean())
    torch.testing.assert_close(mt["gate/l1_read"], alpha_r[smask].mean().detach())
    (l1 - l0).backward()
    assert alpha_r.grad.abs().sum() > 0 and (logit.grad is None or logit.grad.abs().sum() == 0)
    # L1 write term alone (lambda_w) is the mean write gate over valid steps
    l2, _ = gate_loss(logit, alpha_r, b, bmask, smask, 0.0, 3.0)
    torch.testing.assert_close(l2 - l0, 3.0 * torch.sigmoid(logit)[smask].mean())
    # nothing valid -> 0, not NaN
    none = torch.zeros(2, 6, dtype=torch.bool)
    lz, _ = gate_loss(logit, alpha_r, b, none, none, 1.0, 1.0)
    assert lz.item() == 0.0


def test_masked_mean_pool():
    z = torch.tensor([[[1.0], [3.0], [100.0]]])
    assert masked_mean_pool(z, torch.tensor([[True, True, False]])).item() == 2.0
    assert masked_mean_pool(z, torch.tensor([[False, False, False]])).item() == 0.0
    assert masked_mean_pool(z).item() == pytest.approx(104 / 3)


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="memory.max_tokens"):
        MemoryConfig(max_tokens=0)
    with pytest.raises(ConfigError, match="memory.write_threshold"):
        MemoryConfig(write_threshold=1.5)
    with pytest.raises(ConfigError, match="decoder.kind"):
        DecoderConfig(kind="flow")
    with pytest.raises(ConfigError, match="memory.attn_dim"):
        MemoryConfig(heads=3, attn_dim=16)


def test_gate_loss_positive_weight():
    logit = torch.zeros(1, 4)
    b = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    m = torch.ones(1, 4, dtype=torch.bool)
    l1, _ = gate_loss(logit, torch.zeros(1, 4), b, m, m, 0.0, 0.0, pos_weight=1.0)
    l4, _ = gate_loss(logit, torch.zeros(1, 4), b, m, m, 0.0, 0.0, pos_weight=4.0)
    torch.testing.assert_close(l4, l1 * (4 + 3) / 4)  # every term is log 2; the positive one counts 4x


def test_token_recon_loss_standardises_the_target_and_masks_padded_steps():
    """memory.token_recon: L_rec is the masked mean squared error of a linear decoder against x standardised per dim;
    padded steps count for nothing; a decoder that inverts the token exactly scores 0."""
    torch.manual_seed(0)
    cfg = MemoryConfig(token_dim=D, max_tokens=4, heads=2, attn_dim=8, gate_hidden=16, token_recon=1.0)
    m = GatedMemory(cfg, D, DH, DL)
    x = torch.randn(2, 7, D) * torch.linspace(0.01, 10.0, D) + 3.0  # dims of very different scales
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, 4:] = False
    n = mask.sum()
    xs = x[mask]
    target = (x - xs.mean(0)) / xs.std(0, unbiased=False)
    with torch.no_grad():
        m.token_decoder.weight.copy_(torch.eye(D))
        m.token_decoder.bias.zero_()
    assert m.recon_loss(target, x, mask).item() == pytest.approx(0.0, abs=1e-8)  # gamma = the standardised x
    gamma = torch.randn(2, 7, D)
    want = ((gamma - target).pow(2).mean(-1) * mask).sum() / n
    torch.testing.assert_close(m.recon_loss(gamma, x, mask), want)
    garbage = gamma.clone()
    garbage[1, 4:] = 1e6  # padded steps: anything there is ignored
    torch.testing.assert_close(m.recon_loss(garbage, x, mask), want)
    with pytest.raises(ConfigError, match="memory.token_recon"):
        MemoryConfig(token_recon=-1.0)
    with pytest.raises(ConfigError, match="memory.token_recon"):
        make().recon_loss(gamma, x, mask)  # off: no decoder


def test_token_recon_trains_the_tokens_to_keep_their_step_and_never_moves_the_target():
    """In HiMemWAM's loss: off by default (no decoder, no term); on, the term is in the loss, falls on a fixed batch,
    and its gradient reaches the decoder and the token network while the target x gets none through it."""
    from himem.testing.standins import fit, make_batch, make_model, tiny_cfg

    m0 = make_model(tiny_cfg())
    assert m0.memory.token_decoder is None and "loss/token_recon" not in m0(make_batch(tiny_cfg()))[1]
    cfg = tiny_cfg(token_recon=1.0, teacher_warmup_steps=1000)
    m = make_model(cfg)
    b = make_batch(cfg, B=2, L=24)
    out, tg, _ = m.run_parallel(b)
    x = out.x.detach().requires_grad_(True)  # the target alone: L_rec's gradient must not reach it
    m.memory.recon_loss(out.gamma, x, tg["step"]).backward()
    assert x.grad is None
    named = dict(m.named_parameters())
    for name in ("memory.token_decoder.weight", "memory.token_net.0.weight"):
        assert named[name].grad is not None and named[name].grad.abs().sum() > 0, name
    _, metrics = m(b)
    assert metrics["loss/token_recon"] > 0
    losses = fit(m, b, 60, "loss/token_recon")
    assert losses[-1] < 0.5 * losses[0]
