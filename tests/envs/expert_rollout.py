"""Shared by the env tests: roll a task's scripted expert out and keep every observation, action and info."""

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
