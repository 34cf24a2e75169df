"""``himem serve --policy CKPT_DIR``: serve a trained policy over websockets (one session per connection)."""

from __future__ import annotations

import argparse

HELP = "serve a policy over websockets (openpi-style; per-connection sessions)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="checkpoint or run directory of a trained HiMem policy")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--device", default="cpu", help="torch device for inference")


def main(args: argparse.Namespace) -> int:
    from himem._optional import require

    require("websockets", extra="serve", purpose="the policy server")
    require("msgpack", extra="serve", purpose="the policy server")
    from himem.policies.himem_policy import HiMemPolicy
    from himem.serve.server import PolicyServer

    probe = HiMemPolicy.from_pretrained(args.policy, device=args.device)
    meta = probe.metadata() if hasattr(probe, "metadata") else {}
    server = PolicyServer(lambda: HiMemPolicy.from_pretrained(args.policy, device=args.device), metadata=meta,
                          host=args.host, port=args.port)
    print(f"serving {args.policy} on ws://{args.host}:{args.port} (health: http://{args.host}:{args.port}/healthz)")
    server.serve_forever()
    return 0
