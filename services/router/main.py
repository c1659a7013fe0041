"""``flipper-router``: a Zenoh router in a Python session (no ``zenohd`` exists here).

Listens on ``zenoh.router_listen`` (default ``tcp/127.0.0.1:7447``), links to the routers in
``zenoh.router_connect``, and declares ``<prefix>/alive/router``. Services connect to it in
client mode (a router does not relay between peers since zenoh 1.9).
"""

from __future__ import annotations

import argparse
from typing import Any

from shared.service import ServiceContext, main_of


def _body(ctx: ServiceContext) -> None:
    ctx.log.info(
        "routing on %s%s",
        ", ".join(ctx.cfg.zenoh.router_listen),
        f", linked to {', '.join(ctx.cfg.zenoh.router_connect)}"
        if ctx.cfg.zenoh.router_connect
        else "",
    )
    ctx.ready()
    ctx.stop.wait()


def _args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--router-listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint the router listens on",
    )
    p.add_argument(
        "--router-connect", action="append", metavar="ENDPOINT", help="another router to link to"
    )


def _over(args: argparse.Namespace) -> dict[str, Any]:
    return {"zenoh.router_listen": args.router_listen, "zenoh.router_connect": args.router_connect}


main = main_of("router", "Zenoh router for the flipper services.", _body, _args, _over)

if __name__ == "__main__":
    raise SystemExit(main(None))
