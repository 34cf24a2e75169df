"""Shared CLI helpers: build a HiMemConfig from --preset / --config, --budget-scale and ``key=value`` overrides."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from himem.config import PRESET_NAMES, HiMemConfig, apply_overrides, from_dict, get_preset, scaled_budget
from himem.errors import ConfigError


def add_config_arguments(p: argparse.ArgumentParser, budget: bool = False) -> None:
    """--preset / --config / --store / KEY=VALUE; ``budget``: --budget-scale too (commands that train)."""
    p.add_argument("--preset", default="cpu", help=f"named preset: {', '.join(PRESET_NAMES)} (default: cpu; `himem quickstart`'s "
                                                   "config is quickstart)")
    p.add_argument("--config", default=None, help="a config.json (e.g. from a checkpoint) to start from instead of a preset")
    if budget:
        p.add_argument("--budget-scale", type=float, default=1.0,
                       help="multiply the preset's (or --config's) optimizer steps: every stage, the skill discovery, the "
                            "grounding and the teacher-forced warmups (himem.config.BUDGET_STEPS), before the KEY=VALUE "
                            "overrides, which win; as `himem quickstart --budget-scale` (default 1)")
    p.add_argument("--store", default=None, help="episode store directory (sets data.store)")
    p.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. train1.steps=200 data.cameras=front,wrist (also accepted as --train1.steps=200 "
                        "or --train1.steps 200)")


# a bare ``section.field=value`` (or ``seed=1``) token: a config key, then "="
_BARE_OVERRIDE = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*=")


def split_override_flags(tokens: list[str], bare: bool = False) -> tuple[list[str], list[str]]:
    """Pull config overrides out of command-line tokens; return (overrides as ``key=value``, the other tokens).

    ``--a.b=v`` and ``--a.b v`` are overrides (a dotted long option is never a declared flag); the main entry
    point takes them out before argparse runs, so argparse's KEY=VALUE positional cannot swallow the ``v`` of
    ``--a.b v``. ``bare``: ``a.b=v`` tokens too (argparse leaves those over when they follow an option).
    """
    out, rest, i = [], [], 0
    while i < len(tokens):
        u = tokens[i]
        if u.startswith("--") and "." in u.split("=")[0]:
            if "=" in u:
                out.append(u[2:])
            elif i + 1 < len(tokens) and not tokens[i + 1].startswith("--"):
                out.append(f"{u[2:]}={tokens[i + 1]}")
                i += 1
            else:
                raise ConfigError(f"override {u!r}: missing a value (use {u} VALUE or {u}=VALUE)")
        elif bare and _BARE_OVERRIDE.match(u):
            out.append(u)
        else:
            rest.append(u)
        i += 1
    return out, rest


def load_config(args: argparse.Namespace) -> HiMemConfig:
    if args.config:
        path = Path(args.config)
        if path.is_dir():
            path = path / "config.json"
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"--config {args.config}: cannot read a JSON config ({e})") from None
        d = {k: v for k, v in d.items() if not k.startswith("_")}
        cfg = from_dict(HiMemConfig, d)
    else:
        cfg = get_preset(args.preset)
    scale = vars(args).get("budget_scale", 1.0)  # only commands that train declare --budget-scale
    if scale != 1.0:
        cfg = apply_overrides(cfg, scaled_budget(cfg, scale))
    overrides = list(args.overrides) + list(getattr(args, "extra_overrides", []))
    if args.store:
        overrides.append(f"data.store={args.store}")
    return apply_overrides(cfg, overrides) if overrides else cfg
