"""``himem eval --policy expert|CKPT_DIR --task T --episodes N``: success with a 95% Wilson interval."""

from __future__ import annotations

import json
from pathlib import Path

HELP = "roll a policy out closed loop on the built-in suite (seeds disjoint from collection)"


def add_arguments(p) -> None:
    p.add_argument("--policy", required=True, help="'expert' or a checkpoint / run directory (HiMemPolicy)")
    p.add_argument("--task", required=True, help="suite task, e.g. press_button (see docs/suite.md)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default 1_000_000, disjoint from collection)")
    p.add_argument("--image-size", type=int, default=None, help="rendered frame size (default: the checkpoint's, or 64)")
    p.add_argument("--cameras", default=None, help="comma list (default: all cameras of the task)")
    p.add_argument("--delay", type=int, default=None, help="hold steps after the cue is hidden (default: the task's)")
    p.add_argument("--delay-mode", default="wait", choices=["wait", "distractor"],
                   help="fill the delay by holding still (wait) or by pressing the side button (distractor)")
    p.add_argument("--instruction-split", default="train", choices=["train", "heldout", "all"])
    p.add_argument("--no-render", action="store_true", help="skip rendering (only for state-based policies like the expert)")
    p.add_argument("--out", default=None, help="write the result JSON here")


def evaluate(policy_spec: str, task: str, episodes: int, seed_start: int | None = None, progress: bool = True, **env_kwargs) -> dict:
    from himem.envs import make_env
    from himem.eval.rollout import EVAL_SEED_START, rollout, summarize
    from himem.policies.registry import load_policy

    if policy_spec == "expert":
        if env_kwargs.get("image_size") is None:
            env_kwargs["image_size"] = 64
        env = make_env(task, **env_kwargs)
        policy = load_policy(policy_spec, env)
    else:  # a checkpoint: render at the policy's own image size unless told otherwise
        policy = load_policy(policy_spec, None)
        if env_kwargs.get("image_size") is None:
            env_kwargs["image_size"] = int(getattr(policy, "image_size", 64))
        env = make_env(task, **env_kwargs)
    start = EVAL_SEED_START if seed_start is None else int(seed_start)
    seeds = list(range(start, start + int(episodes)))
    results = rollout(policy, env, seeds, progress=progress, desc=f"eval {task}")
    env.close()
    return {"policy": policy_spec, "task": task, "seeds": seeds, "env": env.config(), **summarize(results),
            "per_episode": [r.to_dict() for r in results]}


def main(args) -> int:
    from himem.data.store import atomic_write_text
    from himem.errors import ConfigError
    from himem.eval.rollout import format_table

    if args.episodes < 1:
        raise ConfigError(f"--episodes: expected >= 1, got {args.episodes}")
    cams = args.cameras.split(",") if args.cameras else None
    res = evaluate(args.policy, args.task, args.episodes, args.seed_start, image_size=args.image_size, cameras=cams,
                   delay=args.delay, delay_mode=args.delay_mode, instruction_split=args.instruction_split,
                   render=not args.no_render)
    cols = [("task", "task"), ("policy", "policy"), ("episodes", "episodes"), ("success_rate", "success"),
            ("ci95", "95% Wilson CI"), ("mean_length", "mean length")]
    print(format_table([res], cols))
    if res["failures"]:
        print("failures:", json.dumps(res["failures"]))
    text = json.dumps(res, indent=2)
    if args.out:
        atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        print(json.dumps({k: v for k, v in res.items() if k not in ("per_episode", "seeds")}))
    return 0
