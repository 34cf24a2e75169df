"""ObservationEncoder and its instruction-queried spatial readout (SpatialQuery)."""

import pytest
import torch

from himem.config.policy import PolicyConfig
from himem.errors import ConfigError
from himem.models.encoder import ObservationEncoder, SpatialQuery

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


@pytest.mark.parametrize("queries", [0, 2])
def test_encoder_tokens_and_gradients(queries):
    torch.manual_seed(0)
    enc = ObservationEncoder(_cfg(spatial_queries=queries), cameras=2, proprio_dim=3, image_size=16)
    x, tokens = enc(torch.rand(2, 3, 2, 3, 16, 16), torch.randn(2, 3, 3), ["pick the red block", "pick the blue block"],
                    return_tokens=True)
    assert x.shape == (2, 3, 32)
    assert tokens.shape == (2, 3, (4 if queries else 2) + 2, 32) and enc.num_tokens == tokens.shape[2]
    (x * torch.randn_like(x)).sum().backward()
    assert enc.text.bag.weight.grad.abs().sum() > 0
    if queries:
        assert enc.spatial.query.weight.grad.abs().sum() > 0  # the instruction reaches the spatial attention
        assert enc.spatial.key.weight.grad.abs().sum() > 0


def test_spatial_stage_is_validated():
    with pytest.raises(ConfigError, match="policy.spatial_stage"):
        _cfg(spatial_queries=1, spatial_stage=2)
    with pytest.raises(ConfigError, match="policy.spatial_queries"):
        _cfg(spatial_queries=-1)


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


def test_spatial_query_learns_which_slot_the_instruction_names():
    """Fixed tiny grounding problem: with the spatial query the which-slot loss falls far below chance (ln 3)."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    imgs, names, y = _grounding_batch(48, gen)
    enc = ObservationEncoder(_cfg(spatial_queries=1, spatial_stage=0), cameras=1, proprio_dim=1, image_size=16)
    head = torch.nn.Linear(32, 3)
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)
    proprio = torch.zeros(48, 1, 1)
    for _ in range(150):
        loss = torch.nn.functional.cross_entropy(head(enc(imgs, proprio, names)[:, 0]), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3, loss.item()  # chance is ln 3 = 1.10
