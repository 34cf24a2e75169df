"""``load_policy(spec, env)``: "expert" -> the scripted expert of env's task; a directory -> HiMemPolicy."""

from __future__ import annotations

from pathlib import Path

from himem.errors import ConfigError
from himem.policies.base import Policy


def load_policy(spec: str, env=None) -> Policy:
    """``env`` is needed for the expert (it reads the simulator); a checkpoint ignores it."""
    if spec == "expert":
        if env is None:
            raise ConfigError("--policy expert: the scripted expert needs the environment it acts in; pass env")
        from himem.envs.experts import make_expert

        return make_expert(env)
    path = Path(spec)
    if not path.is_dir():
        raise ConfigError(f"--policy {spec!r}: expected 'expert' or a checkpoint / run directory that exists")
    from himem.policies.himem_policy import HiMemPolicy  # lazy: torch models load only here

    return HiMemPolicy.from_pretrained(path)
