"""Shared CLI helpers: build a HiMemConfig from --preset / --config plus ``key=value`` overrides."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from himem.config import PRESET_NAMES, HiMemConfig, apply_overrides, from_dict, get_preset
from himem.errors import ConfigError


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help=f"named preset: {', '.join(PRESET_NAMES)} (default: cpu)")
    p.add_argument("--config", default=None, help="a config.json (e.g. from a checkpoint) to start from instead of a preset")
    p.add_argument("--store", default=None, help="episode store directory (sets data.store)")
    p.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides, e.g. train1.steps=200 data.cameras=front,wrist (also accepted as --train1.steps=200)")


def split_override_flags(unknown: list[str]) -> tuple[list[str], list[str]]:
    """Turn ``--a.b=v`` / ``--a.b v`` leftovers into overrides; return (overrides, still_unknown)."""
    out, rest, i = [], [], 0
    while i < len(unknown):
        u = unknown[i]
        if u.startswith("--") and "." in u.split("=")[0]:
            if "=" in u:
                out.append(u[2:])
            elif i + 1 < len(unknown) and not unknown[i + 1].startswith("--"):
                out.append(f"{u[2:]}={unknown[i + 1]}")
                i += 1
            else:
                raise ConfigError(f"override {u!r}: missing a value (use {u}=VALUE)")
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
    overrides = list(args.overrides) + list(getattr(args, "extra_overrides", []))
    if args.store:
        overrides.append(f"data.store={args.store}")
    return apply_overrides(cfg, overrides) if overrides else cfg
