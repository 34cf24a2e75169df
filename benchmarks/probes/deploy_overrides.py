"""A trained Stage III checkpoint with deployment-time settings changed, for probes that ask what the policy would do
with another write threshold, bank size or action queue, without training again.

    python benchmarks/probes/deploy_overrides.py CKPT OUT memory.write_threshold=0.8 memory.max_tokens=64
    himem eval --policy OUT --task press_button --episodes 30 --trace --out OUT/eval.json

OUT gets CKPT's model.safetensors and norm_stats.json and its config.json with the overrides applied (validated as
any config override is). Only keys that change how a trained model runs are accepted (``DEPLOY_KEYS``): the weights
were trained under the old values, so the probe measures the trained policy under new ones, not a policy trained
with them. Results of these probes: docs/stage3.md "Nineteenth session".
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from himem.config import HiMemConfig, apply_overrides, to_dict
from himem.config.base import from_dict
from himem.errors import ConfigError
from himem.train.checkpoint import resolve_checkpoint

# settings read when the trained model runs, none of which changes a weight's shape
DEPLOY_KEYS = ("memory.write_threshold", "memory.max_tokens", "memory.fixed_point_iters", "memory.fixed_point_tol")
DEPLOY_SECTIONS = ("inference.",)


def deploy_copy(ckpt: str | Path, out: str | Path, overrides: list[str]) -> Path:
    """Write OUT: CKPT's weights and stats beside its config with ``overrides`` applied. Returns OUT."""
    src = resolve_checkpoint(ckpt)
    for ov in overrides:
        key = ov.split("=", 1)[0].lstrip("-")
        if key not in DEPLOY_KEYS and not key.startswith(DEPLOY_SECTIONS):
            raise ConfigError(f"override {ov!r}: only deployment settings may change on a trained checkpoint "
                              f"({', '.join(DEPLOY_KEYS)}, inference.*); retrain with the others")
    raw = json.loads((src / "config.json").read_text())
    meta = {k: v for k, v in raw.items() if k.startswith("_")}
    cfg = apply_overrides(from_dict(HiMemConfig, {k: v for k, v in raw.items() if not k.startswith("_")}), overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("model.safetensors", "norm_stats.json"):
        if (src / name).exists():
            shutil.copyfile(src / name, out / name)
    meta["_deploy_overrides"] = {"from": str(src), "overrides": list(overrides)}
    (out / "config.json").write_text(json.dumps({**to_dict(cfg), **meta}, indent=2))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt", help="a Stage III checkpoint or run directory (RUN/stage3)")
    ap.add_argument("out", help="the directory to write the edited checkpoint into")
    ap.add_argument("overrides", nargs="+", help="KEY=VALUE, e.g. memory.write_threshold=0.8")
    a = ap.parse_args(argv)
    try:
        out = deploy_copy(a.ckpt, a.out, a.overrides)
    except ConfigError as e:
        raise SystemExit(f"deploy_overrides: {e}") from None
    print(f"wrote {out} ({' '.join(a.overrides)})")


if __name__ == "__main__":
    main()
