"""`stagelab keys`: make a CurveZMQ key pair (NAME.key public, NAME.key_secret secret)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import zmq.auth

from app.cli.common import fail, print_json


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("keys", help="create CurveZMQ key pairs for non-loopback rigs")
    p.add_argument("--out", required=True, help="directory for the key files")
    p.add_argument("--name", action="append", default=None,
                   help="key pair name (repeatable; default: server and client)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    names = args.name or ["server", "client"]
    try:
        out.mkdir(parents=True, exist_ok=True)
        made = []
        for name in names:
            if (out / f"{name}.key_secret").exists():
                return fail(f"{out / (name + '.key_secret')} exists: refusing to overwrite a key")
            public, secret = zmq.auth.create_certificates(str(out), name)
            Path(secret).chmod(0o600)
            made.append({"name": name, "public": str(public), "secret": str(secret)})
    except OSError as exc:
        return fail(f"cannot write keys in {out}: {exc}")
    if args.json:
        print_json({"keys": made})
    else:
        for k in made:
            print(f"{k['name']}: public {k['public']}, secret {k['secret']}")
        print("configure [security] keys_dir, server_key and allowed_clients in the rig config")
    return 0
