"""What every service process shares: common options, logging, signals, the bus lifetime.

``python -m services.<name>`` (and ``python -m sim``) call :func:`service_main`, which parses
``--prefix``, ``--connect``, ``--listen``, ``--mode`` and ``--config``, opens the bus with the
service's liveliness token, runs the service until SIGINT/SIGTERM, and closes the session in
``finally`` (a session left open keeps the process alive).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from typing import Callable

from schemas import keys

from .bus import Bus, BusConfig
from .config import from_dict, load_yaml
from .math_threads import limit_math_threads

log = logging.getLogger(__name__)

RunFn = Callable[[Bus, argparse.Namespace, threading.Event], None]


def common_parser(prog: str, description: str = "") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    bus = parser.add_argument_group("bus")
    bus.add_argument("--prefix", default=None, help=f"key prefix of the cell (default: $SWERVE_PREFIX or {keys.DEFAULT_PREFIX})")
    bus.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    bus.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    bus.add_argument("--mode", choices=("peer", "client", "router"), default=None, help="Zenoh mode (default: client when --connect is given, else peer)")
    bus.add_argument("--config", default=None, metavar="FILE", help="YAML file: a 'bus' section and the service's own settings")
    parser.add_argument("--log-level", default=os.environ.get("SWERVE_LOG_LEVEL", "INFO"))
    return parser


def bus_config_from_args(args: argparse.Namespace, file_data: dict) -> BusConfig:
    """Bus settings: the config file's ``bus`` section, overridden by command-line options."""
    base = from_dict(BusConfig, file_data.get("bus", {}), f"{args.config or 'config'}: bus") if file_data.get("bus") else BusConfig()
    if args.connect:
        base.connect = list(args.connect)
    if args.listen:
        base.listen = list(args.listen)
    if args.mode:
        base.mode = args.mode
    elif args.connect:
        base.mode = "client"
    base.prefix = keys.check_prefix(args.prefix or file_data.get("prefix") or keys.default_prefix())
    return BusConfig(**vars(base))  # re-validate the combination


def service_main(
    name: str,
    run: RunFn,
    argv: list[str] | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    description: str = "",
    prog: str | None = None,
) -> int:
    """Run one service process; returns its exit code.

    ``run(bus, args, stop)`` blocks until ``stop`` is set. ``args.settings`` holds the config
    file's map without its ``bus`` section (empty without --config).
    """
    parser = common_parser(prog or f"python -m {name}", description)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        math_threads = limit_math_threads()
        file_data = load_yaml(args.config) if args.config else {}
        args.settings = {k: v for k, v in file_data.items() if k not in ("bus", "prefix")}
        bus_config = bus_config_from_args(args, file_data)
    except ValueError as e:
        log.error("%s", e)
        return 2

    stop = threading.Event()

    def on_signal(signum, _frame):
        if stop.is_set():  # second signal: the service did not stop in time
            log.error("second %s: exiting now", signal.Signals(signum).name)
            os._exit(1)
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    bus = Bus(bus_config, service=name)
    try:
        log.info("up on prefix %s (%s), math library threads %s", bus.prefix, bus_config.mode, math_threads)
        run(bus, args, stop)
        return 0
    except Exception:
        log.exception("%s failed", name)
        return 1
    finally:
        bus.close()
