"""Is a service alive on the bus? Exit 0 iff its liveliness token is seen within a timeout.

``python -m leafbot.healthcheck SERVICE [--connect EP] [--robot R] [--timeout-s S]`` asks the
Zenoh network for ``leafbot/<robot>/alive/<service>`` (a liveliness query, answered by the
router from the tokens it knows). It reads the same configuration as the services
(`config/default.toml`, ``--config``, ``LEAFBOT_*`` environment, ``--set``), so inside a
container it uses that service's Zenoh config file and credentials. Used by the health
checks in `docker-compose.yml`.

Exit codes: 0 alive, 1 not seen within the timeout, 2 no session could be opened.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

ALIVE = 0
NOT_SEEN = 1
NO_SESSION = 2


def token_seen(session: object, key: str, timeout_s: float) -> bool:
    """True when a liveliness token on `key` answers before `timeout_s` runs out.

    Asks again until the deadline: right after the session opens, the router may not have
    told this client about every token yet.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        for reply in session.liveliness().get(key, timeout=min(left, 1.0)):  # type: ignore[attr-defined]
            if reply.ok is not None and str(reply.ok.key_expr) == key:
                return True
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m leafbot.healthcheck",
        description="Exit 0 iff the service's liveliness token is on the bus.",
    )
    p.add_argument("service", help="service name, e.g. arm (the token leafbot/<robot>/alive/arm)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--robot", help="robot id (default: from the configuration)")
    p.add_argument("--config", metavar="FILE", help="a TOML file over the shipped defaults")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 client config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--timeout-s", type=float, default=3.0, help="how long to look (default 3)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from leafbot import config as config_mod
    from leafbot.runtime import zenoh_settings
    from leafbot.schemas import keys
    from leafbot.services.bus import BusError, open_session

    overrides = [*args.overrides, 'zenoh.mode="client"']
    if args.robot:
        overrides.append(f"robot={json.dumps(args.robot)}")
    if args.connect:
        overrides.append(f"zenoh.connect={json.dumps(args.connect)}")
    if args.zenoh_config:
        overrides.append(f"zenoh.config_file={json.dumps(args.zenoh_config)}")
    say = (lambda _msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    try:
        cfg = config_mod.load(args.config, overrides)
        key = keys.alive_key(cfg.robot, args.service)
        # (a laptop's client config reconnects for ever: the check gives up in its time)
        session = open_session(zenoh_settings(cfg, connect_timeout_s=args.timeout_s))
    except (config_mod.ConfigError, BusError, ValueError) as exc:
        say(f"healthcheck {args.service}: {exc}")
        return NO_SESSION
    try:
        if token_seen(session, key, args.timeout_s):
            say(f"healthcheck {args.service}: alive ({key})")
            return ALIVE
        say(f"healthcheck {args.service}: no token {key} within {args.timeout_s:g} s")
        return NOT_SEEN
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
