"""``armm-server``: load and validate the configuration, then serve the app with uvicorn; and
the offline commands on its state directory: ``token create|list|revoke``, ``audit verify``.

On start it makes sure a first-start operator token exists (``<state dir>/token``, mode 0600,
created when the store holds none) and prints the dashboard URL that carries it, as Jupyter
does; a state file it cannot read, or an address already taken, is one line naming it and a
non-zero exit, before anything starts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import uvicorn

from .access.audit import verify
from .access.roles import Role
from .access.tokens import StateFileError, TokenStore, local_token
from .config import ArmmConfig, ConfigError, json_schema, load_config
from .logs import configure_logging
from .preflight import check_state, compiled_step_missing, taken


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="armm-server", description="The ARMM navigation daemon.")
    parser.add_argument("--config", default="config.yaml", help="configuration file (default: config.yaml)")
    parser.add_argument("--state-dir", default=None, help="state directory (default: the config's access.state_dir)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--ssl-certfile", default=None, help="serve HTTPS (and WSS) with this certificate (PEM)")
    parser.add_argument("--ssl-keyfile", default=None, help="the certificate's private key (PEM)")
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--access-log", action="store_true", help="log every HTTP request (off: transitions only)")
    parser.add_argument("--print-config-schema", action="store_true", help="print the JSON schema and exit")
    commands = parser.add_subparsers(dest="command", metavar="{token,audit}")
    token = commands.add_parser("token", help="API tokens in the state directory").add_subparsers(
        dest="action", required=True)
    create = token.add_parser("create", help="create a token and print it (once)")
    create.add_argument("name")
    create.add_argument("--role", required=True, choices=[r.name for r in Role])
    create.add_argument("--expires-days", type=float, default=None,
                        help="refused after this many days (default: never)")
    token.add_parser("list", help="the tokens' names, roles and creation times")
    revoke = token.add_parser("revoke", help="revoke a token by name (a running daemon sees it at once)")
    revoke.add_argument("name")
    audit = commands.add_parser("audit", help="the audit log in the state directory").add_subparsers(
        dest="action", required=True)
    audit.add_parser("verify", help="check the hash chain; name the first broken row")
    return parser


def _state_dir(args: argparse.Namespace, config: ArmmConfig | None) -> Path:
    if args.state_dir:
        return Path(args.state_dir).expanduser()
    if config is None:
        raise ConfigError("no configuration: give --state-dir")
    return Path(config.access.state_dir).expanduser()


def _offline(args: argparse.Namespace, state_dir: Path) -> int:
    import time

    if args.command == "token":
        store = TokenStore(state_dir / "tokens.json")
        if args.action == "create":
            try:
                if args.expires_days is not None and not args.expires_days > 0:
                    raise ValueError(f"--expires-days must be > 0, not {args.expires_days}")
                expires = None if args.expires_days is None else time.time() + args.expires_days * 86400.0
                print(store.create(args.name, Role.parse(args.role), expires))
            except ValueError as error:
                print(f"armm-server: {error}", file=sys.stderr)
                return 2
        elif args.action == "list":
            for row in store.list():
                created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row["created_s"]))
                expires = row["expires_s"]
                until = "never" if expires is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(expires))
                gone = " (expired)" if expires is not None and expires <= time.time() else ""
                print(f"{row['name']:<24} {row['role']:<9} {row['id']}  {created}  expires {until}{gone}")
        elif not store.revoke(args.name):
            print(f"armm-server: no token named {args.name!r}", file=sys.stderr)
            return 1
        return 0
    verdict = verify(state_dir / "audit.db")
    if verdict.ok:
        print(f"audit log {state_dir / 'audit.db'}: chain verifies, {verdict.rows} rows "
              f"({verdict.first_seq}…{verdict.last_seq})")
        return 0
    print(f"audit log {state_dir / 'audit.db'}: BROKEN at row {verdict.broken_seq}: {verdict.reason} "
          f"({verdict.rows} rows before it verify)", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.print_config_schema:
        print(json_schema())
        return 0
    configure_logging(args.log_level)
    config: ArmmConfig | None = None
    try:
        if args.command is None or not args.state_dir:
            config = load_config(args.config)
            if args.state_dir:
                config = config.model_copy(update={"access": config.access.model_copy(
                    update={"state_dir": args.state_dir})})
        state_dir = _state_dir(args, config)
        if args.command is not None:
            return _offline(args, state_dir)
        assert config is not None
        check_state(state_dir)
        problem = compiled_step_missing(config) or taken(config, args.host, args.port)
        if problem:
            print(f"armm-server: {problem}", file=sys.stderr)
            return 1
        token, created = local_token(state_dir)
    except (ConfigError, StateFileError) as error:
        print(f"armm-server: {error}", file=sys.stderr)
        return 2
    from .app import create_app

    tls = bool(args.ssl_certfile)
    if tls != bool(args.ssl_keyfile):
        print("armm-server: --ssl-certfile and --ssl-keyfile go together", file=sys.stderr)
        return 2
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    url = f"{'https' if tls else 'http'}://{shown}:{args.port}/"
    if token is not None:
        where = "created" if created else "kept"
        print(f"ARMM dashboard: {url}?token={token}\n  (operator token {where} in {state_dir / 'token'}; "
              "command-line clients: --token or ARMM_TOKEN)", flush=True)
    else:
        print(f"ARMM dashboard: {url}  (give it a token: {url}?token=…; `armm-server token create`)", flush=True)
    uvicorn.run(create_app(config, served_host=args.host), host=args.host, port=args.port,
                log_level=args.log_level, access_log=args.access_log, ws_ping_interval=20.0, ws_ping_timeout=20.0,
                ssl_certfile=args.ssl_certfile, ssl_keyfile=args.ssl_keyfile,
                # deflating every telemetry frame once per client cost the control loops ~4 % of a
                # core with 20 clients (profiled); the console sits on the lab's LAN
                ws_per_message_deflate=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
