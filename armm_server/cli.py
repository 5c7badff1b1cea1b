"""``armm-server``: load and validate the configuration, then serve the app with uvicorn."""

from __future__ import annotations

import argparse
import sys

import uvicorn

from .config import ConfigError, json_schema, load_config
from .logs import configure_logging


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="armm-server", description="The ARMM navigation daemon.")
    parser.add_argument("--config", default="config.yaml", help="configuration file (default: config.yaml)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--access-log", action="store_true", help="log every HTTP request (off: transitions only)")
    parser.add_argument("--print-config-schema", action="store_true", help="print the JSON schema and exit")
    args = parser.parse_args(argv)
    if args.print_config_schema:
        print(json_schema())
        return 0
    configure_logging(args.log_level)
    try:
        config = load_config(args.config)
    except ConfigError as error:
        print(f"armm-server: {error}", file=sys.stderr)
        return 2
    from .app import create_app

    uvicorn.run(create_app(config), host=args.host, port=args.port, log_level=args.log_level,
                access_log=args.access_log, ws_ping_interval=20.0, ws_ping_timeout=20.0,
                # deflating every telemetry frame once per client cost the control loops ~4 % of a
                # core with 20 clients (profiled); the console sits on the lab's LAN
                ws_per_message_deflate=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
