"""ObservationEncoder and its instruction-queried spatial readouts (SpatialQuery over a stage map, PixelQuery over pixels)."""

import pytest
import torch

from himem.config.policy import PolicyConfig
from himem.errors import ConfigError, DataError
from himem.models.encoder import ObservationEncoder, PixelQuery, SpatialQuery, palette_features

COLOURS = {"red": (1.0, 0.1, 0.1), "green": (0.1, 1.0, 0.1), "blue": (0.1, 0.1, 1.0)}


def test_spatial_query_shapes_attention_and_coordinates():
    torch.manual_seed(0)
    sq = SpatialQuery(channels=6, dim=16, queries=3)
    tok, att = sq(torch.randn(5, 6, 4, 4), torch.randn(5, 16), return_attention=True)
    assert tok.shape == (5, 16) and att.shape == (5, 3, 16)
    torch.testing.assert_close(att.sum(-1), torch.ones(5, 3))


def test_spatial_query_soft_argmax_points_at_the_matching_position():
    """A key that only one position has, and a query equal to it: the soft-argmax lands on that position."""
    sq = SpatialQuery(channels=2, dim=2, queries=1)
    with torch.no_grad():
        sq.key.weight.copy_(torch.eye(2)[:, :, None, None] * 20.0)
        sq.key.bias.zero_()
        sq.query.weight.copy_(torch.eye(2))
        sq.query.bias.zero_()
        sq.offset.zero_()
    fmap = torch.zeros(1, 2, 4, 4)
    fmap[0, 0, 1, 3] = 1.0  # channel 0 at row 1, column 3
    fmap[0, 1, 2, 0] = 1.0  # channel 1 at row 2, column 0
    _, att = sq(fmap, torch.tensor([[1.0, 0.0]]), return_attention=True)
    assert int(att[0, 0].argmax()) == 1 * 4 + 3
    _, att = sq(fmap, torch.tensor([[0.0, 1.0]]), return_attention=True)
    assert int(att[0, 0].argmax()) == 2 * 4 + 0


def _cfg(**kw):
    base = {"hidden_dim": 32, "image_widths": [8, 16], "planner_layers": 1, "planner_heads": 2, "executor_hidden": 32,
            "executor_layers": 1}
    return PolicyConfig(**(base | kw))


def test_pixel_query_finds_the_queried_colour_and_its_position_bias_masks_a_distractor():
    pq = PixelQuery(dim=3, queries=1, cameras=2, image_size=8, key_dim=3)
    with torch.no_grad():
        pq.key.weight.copy_(torch.eye(3)[:, :, None, None])
        pq.key.bias.zero_()
        pq.query.weight.copy_(torch.eye(3) * 10.0)  # cond = a colour direction
        pq.query.bias.zero_()
    img = torch.zeros(2, 3, 8, 8)  # two views of one frame (view index fastest)
    img[0, 0, 2, 5] = 1.0  # view 0: a red pixel at row 2, column 5
    img[1, 0, 6, 1] = 1.0  # view 1: a red pixel at row 6, column 1
    img[0, 2, 7, 7] = 1.0  # view 0: a blue pixel
    red = torch.tensor([[1.0, 0.0, 0.0]]).expand(2, 3)
    tok, att = pq(img, red, return_attention=True)
    assert tok.shape == (2, 3) and att.shape == (2, 1, 64)
    torch.testing.assert_close(att.sum(-1), torch.ones(2, 1))
    assert int(att[0, 0].argmax()) == 2 * 8 + 5 and int(att[1, 0].argmax()) == 6 * 8 + 1
    assert int(pq(img, torch.tensor([[0.0, 0.0, 1.0]]).expand(2, 3), return_attention=True)[1][0, 0].argmax()) == 63
    with torch.no_grad():
        pq.pos[0, 0, 2 * 8 + 5] = -1e4  # view 0 learns to ignore that place (the suite's red lamp)
    _, att = pq(img, red, return_attention=True)
    assert int(att[0, 0].argmax()) != 2 * 8 + 5 and int(att[1, 0].argmax()) == 6 * 8 + 1  # view 1 unchanged
    with pytest.raises(DataError, match="PixelQuery"):
        pq(torch.zeros(3, 3, 8, 8), torch.zeros(3, 3))  # not a whole number of 2-view frames


def test_palette_init_covers_rare_colours_and_is_deterministic():
    """A k-means of the *distinct* colours: a 2x2 red block on a large grey table still gets a palette entry."""
    torch.manual_seed(0)
    img = torch.full((6, 3, 8, 8), 0.5) + 0.02 * torch.rand(6, 3, 8, 8)  # a grey table with a little shading
    img[:, :, 1:3, 1:3] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # a small red block
    img[:, :, 5:7, 4:6] = torch.tensor([0.1, 0.1, 0.9])[:, None, None]  # a small blue block
    pq = PixelQuery(dim=4, queries=1, cameras=2, image_size=8, palette=3)
    pal = pq.init_palette(img).clone()
    assert pal.shape == (3, 4)  # in the key space: chromaticity and brightness
    for rgb in ((0.9, 0.1, 0.1), (0.1, 0.1, 0.9), (0.5, 0.5, 0.5)):
        assert (pal - palette_features(torch.tensor(rgb))).norm(dim=-1).min() < 0.05, (rgb, pal)
    torch.testing.assert_close(PixelQuery(dim=4, queries=1, cameras=2, image_size=8, palette=3).init_palette(img), pal)
    with pytest.raises(DataError, match="distinct colours"):
        PixelQuery(dim=4, queries=1, cameras=2, image_size=8, palette=40).init_palette(img[:, :, :1, :1])
    with pytest.raises(ConfigError, match="spatial_palette"):
        PixelQuery(dim=4, queries=1, cameras=2, image_size=8).init_palette(img)


def test_palette_query_finds_the_queried_colour_and_gradients_reach_the_query():
    pq = PixelQuery(dim=2, queries=1, cameras=1, image_size=8, palette=3)
    with torch.no_grad():
        pq.palette.copy_(palette_features(torch.tensor([[0.5, 0.5, 0.5], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]])))  # table, red, blue
        pq.query.weight.zero_()
        pq.query.bias.zero_()
        pq.query.weight[1, 0], pq.query.weight[2, 1] = 20.0, 20.0  # cond (1, 0) -> red, (0, 1) -> blue
    img = torch.full((1, 3, 8, 8), 0.5) + 0.05 * torch.rand(1, 3, 8, 8)  # shading: the nearest palette colour still holds
    img[0, :, 2, 5] = torch.tensor([0.9, 0.1, 0.1])
    img[0, :, 6, 1] = torch.tensor([0.1, 0.1, 0.9])
    tok, att = pq(img, torch.tensor([[1.0, 0.0]]), return_attention=True)
    assert int(att[0, 0].argmax()) == 2 * 8 + 5 and att[0, 0].max() > 0.5  # one pixel among 64 holds most of the mass
    _, att = pq(img, torch.tensor([[0.0, 1.0]]), return_attention=True)
    assert int(att[0, 0].argmax()) == 6 * 8 + 1
    (tok * torch.randn_like(tok)).sum().backward()
    for name in ("log_scale", "pos"):
        assert getattr(pq, name).grad.abs().sum() > 0, name
    assert pq.query.weight.grad.abs().sum() > 0
    assert "palette" in pq.state_dict() and not pq.palette.requires_grad  # fixed at init, saved with the checkpoint


def test_chained_palette_query_looks_for_the_colour_query_0_found():
    """spatial_chain: query 0 is steered to a fixed place (the 'pedestal'), finds the colour there, and query 1, whose
    own logits prefer no colour, attends to the *other* pixel of that colour (the inhibition keeps it off the pedestal);
    gradients reach beta, the inhibition and query 0."""
    pq = PixelQuery(dim=2, queries=2, cameras=1, image_size=8, palette=3, chain=True)
    with torch.no_grad():
        pq.palette.copy_(palette_features(torch.tensor([[0.5, 0.5, 0.5], [0.9, 0.1, 0.1], [0.1, 0.1, 0.9]])))  # table, red, blue
        pq.query.weight.zero_()
        pq.query.bias.zero_()
        pq.query.bias[1:3] = 3.0  # query 0 prefers the block colours (red, blue) over the table
        pq.pos.zero_()
        pq.pos[0, 0] = -30.0
        pq.pos[0, 0, 0 * 8 + 7] = 0.0  # query 0 only looks at pixel (0, 7): the pedestal; query 1 has no position bias
    cond = torch.zeros(2, 2)
    img = torch.full((2, 3, 8, 8), 0.5)
    red, blue = torch.tensor([0.9, 0.1, 0.1]), torch.tensor([0.1, 0.1, 0.9])
    img[:, :, 5, 2], img[:, :, 5, 6] = red[None, :], blue[None, :]  # the two candidates, same places in both frames
    img[0, :, 0, 7], img[1, :, 0, 7] = blue, red  # the cue on the pedestal differs
    tok, att, colour = pq(img, cond, return_attention=True, return_colour=True)
    assert colour.shape == (2, 3) and torch.allclose(colour.sum(-1), torch.ones(2))
    assert int(colour[0].argmax()) == 2 and int(colour[1].argmax()) == 1  # query 0 read the pedestal's colour
    assert int(att[0, 1].argmax()) == 5 * 8 + 6 and int(att[1, 1].argmax()) == 5 * 8 + 2  # query 1 found the match
    (tok * torch.randn_like(tok)).sum().backward()
    assert pq.chain_beta.grad.abs().sum() > 0 and pq.chain_inhibit.grad.abs().sum() > 0 and pq.query.bias.grad[:3].abs().sum() > 0
    plain = PixelQuery(dim=2, queries=2, cameras=1, image_size=8, palette=3)
    plain.load_state_dict({k: v for k, v in pq.state_dict().items() if not k.startswith("chain_")})
    _, att_plain = plain(img, cond, return_attention=True)
    assert torch.allclose(att_plain[0, 1], att_plain[1, 1])  # without the chain query 1 cannot tell the frames apart
    with pytest.raises(ConfigError, match="palette"):
        PixelQuery(dim=2, queries=2, cameras=1, image_size=8, chain=True)


def test_palette_key_keeps_a_blocks_shades_together_and_tells_orange_from_yellow():
    """The key space is chromaticity + a little brightness: a block's lit and shadowed faces share an entry, orange and
    yellow (close in RGB) do not, and the lookup table gives exactly the direct nearest-entry computation."""
    from himem.envs.memsuite.scene import COLORS

    names = ["red", "orange", "yellow", "green", "blue", "purple", "cyan"]
    img = torch.full((4, 3, 16, 16), 0.55)  # a grey table
    for i, n in enumerate(names):
        rgb = torch.tensor(COLORS[n][:3])
        img[:, :, 2 * i, 0:2] = rgb[:, None]  # the lit face
        img[:, :, 2 * i, 2:4] = 0.7 * rgb[:, None]  # the face in shadow
    img[:, :, 15] = torch.linspace(0.2, 0.8, 16)  # a strip of greys (the robot, the bin)
    img = (img * 255).round() / 255  # 8-bit, like a render
    pq = PixelQuery(dim=4, queries=1, cameras=1, image_size=16, palette=10)
    pq.init_palette(img)
    near = pq.nearest(img.flatten(2))  # (4, 256)
    torch.testing.assert_close(near, pq._nearest_direct(img.flatten(2).transpose(1, 2).reshape(-1, 3)).reshape(4, -1))
    entry = near[0].reshape(16, 16)
    for i, n in enumerate(names):
        assert entry[2 * i, 0] == entry[2 * i, 3], f"{n}: lit and shadowed faces in different entries"
    assert len({int(entry[2 * i, 0]) for i in range(len(names))}) == len(names)  # every colour its own entry
    assert int(entry[2 * names.index("orange"), 0]) != int(entry[2 * names.index("yellow"), 0])
    state = {k: v.clone() for k, v in pq.state_dict().items()}
    with torch.no_grad():
        pq.palette.copy_(torch.roll(pq.palette, 1, 0))  # a changed palette rebuilds the table
    assert not torch.equal(pq.nearest(img.flatten(2)), near)
    pq.load_state_dict(state)
    assert torch.equal(pq.nearest(img.flatten(2)), near)


def test_palette_needs_the_pixel_source():
    with pytest.raises(ConfigError, match="policy.spatial_palette"):
        _cfg(spatial_queries=1, spatial_palette=8)  # spatial_source=stage
    with pytest.raises(ConfigError, match="policy.spatial_palette"):
        _cfg(spatial_queries=1, spatial_source="pixels", spatial_palette=-1)
    with pytest.raises(ConfigError, match="policy.spatial_palette"):
        _cfg(spatial_queries=1, spatial_source="pixels", spatial_palette=300)  # the lookup table holds uint8 indices
    with pytest.raises(ConfigError, match="policy.spatial_chain"):
        _cfg(spatial_queries=1, spatial_source="pixels", spatial_palette=8, spatial_chain=True)  # nothing to chain to
    with pytest.raises(ConfigError, match="policy.spatial_chain"):
        _cfg(spatial_queries=2, spatial_source="pixels", spatial_chain=True)  # no palette


@pytest.mark.parametrize(("queries", "source"), [(0, "stage"), (2, "stage"), (2, "pixels"), (2, "both")])
def test_encoder_tokens_and_gradients(queries, source):
    torch.manual_seed(0)
    enc = ObservationEncoder(_cfg(spatial_queries=queries, spatial_source=source), cameras=2, proprio_dim=3, image_size=16)
    x, tokens = enc(torch.rand(2, 3, 2, 3, 16, 16), torch.randn(2, 3, 3), ["pick the red block", "pick the blue block"],
                    return_tokens=True)
    assert x.shape == (2, 3, 32)
    readouts = {"stage": 1, "pixels": 1, "both": 2}[source] if queries else 0
    assert tokens.shape == (2, 3, 2 * (1 + readouts) + 2, 32) and enc.num_tokens == tokens.shape[2]
    (x * torch.randn_like(x)).sum().backward()
    assert enc.text.bag.weight.grad.abs().sum() > 0
    if queries:
        assert enc.spatial.query.weight.grad.abs().sum() > 0  # the instruction reaches the spatial attention
        assert enc.spatial.key.weight.grad.abs().sum() > 0
    if source == "both":  # a pixel query and a stage-map query per view; memory.spatial_read reads the stage map
        assert enc.spatial.pos.grad.abs().sum() > 0 and enc.spatial_stage_query.query.weight.grad.abs().sum() > 0
        assert enc.encode(torch.rand(1, 2, 2, 3, 16, 16), torch.randn(1, 2, 3), ["x"]).spatial_map.shape[3] != 3
    if source == "pixels":  # the spatial map is the frame itself (what memory.spatial_read then queries)
        assert enc.spatial.pos.grad.abs().sum() > 0
        imgs = torch.rand(1, 2, 2, 3, 16, 16)
        assert torch.equal(enc.encode(imgs, torch.randn(1, 2, 3), ["x"]).spatial_map, imgs)


@pytest.mark.parametrize(("queries", "source"), [(0, "stage"), (2, "stage"), (2, "pixels"), (2, "both")])
def test_encoder_mask_skips_padded_frames_without_changing_real_steps(queries, source):
    torch.manual_seed(0)
    enc = ObservationEncoder(_cfg(spatial_queries=queries, spatial_source=source), cameras=2, proprio_dim=3, image_size=16)
    imgs, prop, instr = torch.rand(2, 4, 2, 3, 16, 16), torch.randn(2, 4, 3), ["pick the red block", "pick the blue block"]
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]])  # the second episode ends after 2 steps
    calls = []
    hook = enc.vision.stages[0].register_forward_hook(lambda m, inp, out: calls.append(inp[0].shape[0]))
    full, masked = enc.encode(imgs, prop, instr), enc.encode(imgs, prop, instr, mask=mask)
    hook.remove()
    assert calls == [16, 12]  # 2 x 4 steps x 2 views, then the 6 real steps x 2 views
    for a, b in ((full.x, masked.x), (full.tokens, masked.tokens), (full.spatial_map, masked.spatial_map)):
        torch.testing.assert_close(a[mask], b[mask])
    if source == "stage":
        assert masked.spatial_map[~mask].abs().sum() == 0  # padded frames were never encoded
    # the same gradients from a loss on the real steps
    w = torch.randn_like(full.x)
    g_full = torch.autograd.grad((full.x * w)[mask].sum(), list(enc.parameters()), allow_unused=True)
    g_mask = torch.autograd.grad((masked.x * w)[mask].sum(), list(enc.parameters()), allow_unused=True)
    for a, b in zip(g_full, g_mask, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b)
    x_all = enc(imgs, prop, instr, mask=torch.ones(2, 4, dtype=torch.bool))  # all real: the plain call
    torch.testing.assert_close(x_all, full.x)
    with pytest.raises(DataError, match="mask must be"):
        enc(imgs, prop, instr, mask=mask[:, :3])


def test_spatial_stage_is_validated():
    with pytest.raises(ConfigError, match="policy.spatial_stage"):
        _cfg(spatial_queries=1, spatial_stage=2)
    with pytest.raises(ConfigError, match="policy.spatial_queries"):
        _cfg(spatial_queries=-1)
    with pytest.raises(ConfigError, match="policy.spatial_source"):
        _cfg(spatial_queries=1, spatial_source="pixel")


def _grounding_batch(n, gen):
    """Three coloured squares at the three slots of a 16 px frame; the instruction names one; the label is its slot."""
    imgs = torch.zeros(n, 1, 1, 3, 16, 16)
    names, labels = [], []
    for i in range(n):
        order = torch.randperm(3, generator=gen).tolist()
        for slot, c in enumerate(order):
            imgs[i, 0, 0, :, 6:10, 1 + 5 * slot : 5 + 5 * slot] = torch.tensor(list(COLOURS.values())[c])[:, None, None]
        target = int(torch.randint(3, (1,), generator=gen))
        names.append(f"put the {list(COLOURS)[order[target]]} block in the bin")
        labels.append(target)
    return imgs, names, torch.tensor(labels)


@pytest.mark.parametrize(("source", "palette"), [("stage", 0), ("pixels", 0), ("pixels", 4)])
def test_spatial_query_learns_which_slot_the_instruction_names(source, palette):
    """Fixed tiny grounding problem: with the spatial query the which-slot loss falls far below chance (ln 3)."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    imgs, names, y = _grounding_batch(48, gen)
    enc = ObservationEncoder(_cfg(spatial_queries=1, spatial_stage=0, spatial_source=source, spatial_palette=palette),
                             cameras=1, proprio_dim=1, image_size=16)
    if palette:
        enc.spatial.init_palette(imgs.flatten(0, 2))
    head = torch.nn.Linear(32, 3)
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)
    proprio = torch.zeros(48, 1, 1)
    for _ in range(150):
        loss = torch.nn.functional.cross_entropy(head(enc(imgs, proprio, names)[:, 0]), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3, loss.item()  # chance is ln 3 = 1.10


def test_palette_table_fills_as_colours_are_seen_and_matches_the_whole_table():
    """The lookup table computes a colour when a frame first shows it: whatever the batches and their order, every
    entry equals the nearest-entry computation over all 256^3 colours at once, and a colour seen before is not
    computed again."""
    from himem.models import encoder as E

    g = torch.Generator().manual_seed(0)
    pq = PixelQuery(dim=4, queries=1, cameras=1, image_size=8, palette=16)
    pq.init_palette(torch.rand(6, 3, 8, 8, generator=g))
    every = torch.arange(1 << 24)
    whole = torch.cat([pq._nearest_direct(E._rgb8_at(every[s : s + (1 << 20)])) for s in range(0, 1 << 24, 1 << 20)])
    for n in (1, 64, 4096, 200_000):  # batches of many sizes fill the table
        code = torch.randint(0, 1 << 24, (n,), generator=g)
        pix = E._rgb8_at(code).t()[None]  # (1, 3, n)
        assert torch.equal(pq.nearest(pix)[0], whole[code])
    filled = int((pq._lut >= 0).sum())
    assert 0 < filled < 250_000  # only the colours seen
    calls = []
    direct = pq._nearest_direct
    pq._nearest_direct = lambda rgb: calls.append(len(rgb)) or direct(rgb)
    pq.nearest(E._rgb8_at(code).t()[None])  # every colour known: nothing computed
    assert calls == []
    assert torch.equal(pq._lut[pq._lut >= 0], whole[pq._lut >= 0].to(torch.int16))
