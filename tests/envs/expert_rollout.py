"""Shared by the env tests: roll a task's scripted expert out and keep every observation, action and info."""

import numpy as np

from himem.envs.experts import make_expert


def run_expert(env, seed, cue=None, max_steps=None):
    ex = make_expert(env)
    obs, info = env.reset(seed=seed, options=None if cue is None else {"cue": cue})
    ex.reset(seed)
    obs_list, acts, infos, done = [obs], [], [info], False
    while not done:
        a = ex.select_action(obs)
        obs, _, term, trunc, info = env.step(a)
        obs_list.append(obs)
        acts.append(a)
        infos.append(info)
        done = term or trunc or (max_steps is not None and len(acts) >= max_steps)
    return obs_list, acts, infos


def same_obs(o1, o2) -> bool:
    return np.array_equal(o1["proprio"], o2["proprio"]) and all(np.array_equal(o1["images"][c], o2["images"][c]) for c in o1["images"])


def cue_blind_stretch(a, b):
    """Two rollouts ``(obs, acts, infos)`` of cue-only variants, aligned at their cue-hiding steps.

    The expert's moves take as long as their distances need, so when the robot acts while the cue is visible
    (put_back_block, swap_blocks) the cue may be hidden at different steps in the two variants. Returns
    ``(ha, hb, d)``: the hiding steps and the number of aligned steps k from the hiding on for which the actions
    agree (actions ha + d and hb + d are the first that differ; None when they never do). The memory property
    is that observations ha + k and hb + k are identical for every k <= d, and d is at least the delay.
    """
    (_, aa, ia), (_, ab, ib) = a, b
    ha, hb = ia[-1]["cue_hidden_step"], ib[-1]["cue_hidden_step"]
    n = min(len(aa) - ha, len(ab) - hb)
    d = next((k for k in range(n) if not np.array_equal(aa[ha + k], ab[hb + k])), None)
    return ha, hb, d
