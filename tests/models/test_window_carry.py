"""memory.carry_across_windows learns what deployment needs: a cue more than one window before the step that needs it.

The tiny problem (T = 20 steps, 8-step windows, so windows 0-7, 8-15, 16-19):

- a cue c = +-1 shows in the proprio at steps 0 and 1 only, and the Stage II skill label of those steps names it
  (zbar^h = 3c there, the skill latent of the cue event, and 0 everywhere else); b_bar = 1 at step 1, so the
  teacher-forced bank writes the cue there;
- from step 12 on a "go" flag is up in the proprio and the action is a_t = (c, noise); before that its first
  dimension is 0;
- b_bar = 1 also at steps 9 and 17, so every window writes, with and without the cue in view.

The cue is 11 steps before the first step that needs it, more than one window. Trained on stream batches whose rows
play each episode's windows in order (StreamBatches, trim_collate, HiMemWAM.forward as Stage III runs them), with the
bank carried across the windows, the deployed step-by-step pass over held-out episodes gets the late action right.
With the bank emptied at every window start (memory.carry_across_windows=false, everything else equal) the same test
fails: no window that needs the cue has it, the model learns to predict 0 there, and deployed its late error stays far
from the carried model's.
"""

import dataclasses

import pytest
import torch

from himem import constants as C
from himem.data.collate import trim_collate
from himem.data.sampler import StreamBatches
from himem.testing.standins import make_model, tiny_cfg

T, W, CUE_STEPS, NEED = 20, 8, 2, 12  # episode length, window, cue visible at steps 0..1, needed from step 12 on
BOUNDARIES = (1, 9, 17)  # b_bar = 1: the cue step, and one step in each later window


def episode(cue: float, g: torch.Generator, D_l: int, D_h: int) -> dict:
    """One episode's per-step arrays: proprio (T, 3), action (T, 2), Z^l (T-1, D_l), zbar^h (T-1, D_h), b_bar (T-1,)."""
    go = (torch.arange(T) >= NEED).float()
    prop = torch.stack([cue * (torch.arange(T) < CUE_STEPS).float(), go, 0.1 * torch.randn(T, generator=g)], -1)
    act = torch.stack([cue * go, 0.1 * torch.randn(T, generator=g)], -1)
    zh = torch.zeros(T - 1, D_h)
    zh[:CUE_STEPS] = 3.0 * cue
    b = torch.zeros(T - 1)
    b[list(BOUNDARIES)] = 1.0
    return {"prop": prop, "act": act, "zl": torch.zeros(T - 1, D_l), "zh": zh, "b": b}


def item(ep: dict, index: int, start: int, L: int, cfg) -> dict:
    """The WindowDataset item of steps [start, start + L) of an episode, padded past its end (as the sampler pads)."""
    n, m = min(L, T - start), max(0, min(L, T - 1 - start))  # steps inside; transitions inside (Z^l has T-1 rows)

    def rows(x, count, edge=False):
        out = torch.zeros(L, *x.shape[1:])
        out[:count] = x[start : start + count]
        if edge and count < L:
            out[count:] = x[start + count - 1]
        return out

    inside, labelled = torch.arange(L) < n, torch.arange(L) < m
    S, V = cfg.data.image_size, len(cfg.data.cameras)
    return {
        C.OBS_IMAGES: torch.zeros(L, V, 3, S, S), C.OBS_PROPRIO: rows(ep["prop"], n, edge=True),
        C.ACTIONS: rows(ep["act"], n), C.ACTIONS_MASK: inside, C.IN_EPISODE_MASK: inside,
        C.TIMESTEP: torch.arange(start, start + L).clamp(max=T - 1), C.EPISODE_INDEX: torch.tensor(index),
        C.EPISODE_LENGTH: torch.tensor(T), C.OBS_INSTRUCTION: "remember the cue",
        C.LATENT_L: rows(ep["zl"], m), C.LATENT_L_MASK: labelled, C.LATENT_H: rows(ep["zh"], m),
        C.LATENT_H_MASK: labelled, C.BOUNDARY: rows(ep["b"][:, None], m)[:, 0], C.BOUNDARY_MASK: labelled,
    }


def episodes(n: int, seed: int, cfg) -> tuple[list[dict], torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cues = torch.tensor([1.0, -1.0]).repeat(n // 2)
    return [episode(float(c), g, cfg.tokenizer.latent_dim, cfg.skills.skill_dim) for c in cues], cues


def train_and_deploy(carry: bool, steps: int = 800, batch: int = 16, n_train: int = 32, seed: int = 0) -> dict:
    cfg = tiny_cfg(carry_across_windows=carry, teacher_warmup_steps=10**6, max_tokens=4)  # teacher-forced writes
    cfg.data = dataclasses.replace(cfg.data, window=W)
    K = cfg.data.chunk
    model = make_model(cfg, seed=seed)
    train, _ = episodes(n_train, seed, cfg)
    index = [(i, s) for i in range(n_train) for s in range(0, T, W)]  # WindowDataset(starts="consecutive", stride=W)
    windows = [[k for k, (i, _) in enumerate(index) if i == e] for e in range(n_train)]
    order, collate = iter(StreamBatches(windows, batch, seed=seed)), trim_collate(K)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    for step in range(steps):
        model.on_step(step)
        loss, _ = model(collate([item(train[i], i, s, W + K - 1, cfg) for i, s in (index[k] for k in next(order))]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    # deployed: the step-by-step pass over whole held-out episodes, the bank carried from step 0 to the end (writes at
    # b_bar = 1, as in training)
    model.eval()
    test, cues = episodes(8, seed + 1, cfg)
    whole = collate([item(ep, 100 + j, 0, T + K - 1, cfg) for j, ep in enumerate(test)])
    with torch.no_grad():
        seq, _ = model.run_sequential(whole, teacher=True)
    late = seq.act.actions[:, NEED:T, 0, 0]  # (8, T - NEED): the first action of each late step's chunk
    return {"mse": float((late - cues[:, None]).pow(2).mean()), "acc": float((late.sign() == cues[:, None]).float().mean())}


@pytest.mark.parametrize("carry", [True, False], ids=["carried", "reset_every_window"])
def test_a_cue_more_than_one_window_back_is_learned_only_with_the_carried_bank(carry):
    res = train_and_deploy(carry)
    print(f"carry_across_windows={carry}: late-step action mse {res['mse']:.3f}, sign right {100 * res['acc']:.0f}%")
    # train_and_deploy's 800 steps let the carried model converge whatever the CPU's kernels (docs/stage3.md,
    # "Windows that carry the bank"); the reset bank cannot learn the cue at any length
    if carry:  # learned: the late action is right in every held-out episode
        assert res["mse"] < 0.1 and res["acc"] == 1.0, res
    else:  # near chance: predicting 0 gives mse 1, and the signs are a coin toss
        assert res["mse"] > 0.8 and res["acc"] <= 0.75, res
