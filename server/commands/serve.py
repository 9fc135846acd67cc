"""`mothership serve`: the operator console — FastAPI on uvicorn plus the viser 3D view (issue 6).

    mothership serve [--config FILE] [--data-dir DIR] [--host 127.0.0.1] [--port 8000]
                     [--viser-port 8080] [--allow-remote]

Builds the devices from config (simulation by default), prints the URL and where the admin token
is. It listens on loopback only unless --allow-remote is given: the console moves a robot.
"""

from __future__ import annotations

import argparse
import ipaddress
from pathlib import Path

from server.cli_errors import CliError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("serve", help="run the operator console (web UI, REST API, 3D view)")
    parser.add_argument("--config", type=Path, default=None, help="lab config TOML (default: config/default.toml)")
    parser.add_argument("--data-dir", type=Path, default=Path("data"), help="database, admin token (default: ./data)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="HTTP port (default: 8000)")
    parser.add_argument("--viser-port", type=int, default=8080, help="port of the viser 3D view (0: none)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow --host to be a non-loopback address (anyone who can reach it can sign in "
                             "with a token; use TLS in front of it)")
    parser.set_defaults(handler=run)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    if not is_loopback(args.host) and not args.allow_remote:
        raise CliError(f"--host {args.host}: not a loopback address; the console moves a robot, so listening "
                       "beyond this machine needs --allow-remote")
    for name, port in (("--port", args.port), ("--viser-port", args.viser_port)):
        if not 0 <= port <= 65535:
            raise CliError(f"{name} {port}: expected 0–65535")
    if args.config is not None and not args.config.exists():
        from drivers.config_files import resolve_config_path  # noqa: PLC0415 - accepts names in config/

        resolve_config_path(args.config)  # raises ConfigError naming the file
    import sys  # noqa: PLC0415

    import uvicorn  # noqa: PLC0415 - heavy; only for this command

    # The event loop shares the GIL with the grabber, the state sampler and (in simulation) the
    # twins and the renderer; a 1 ms switch interval (default 5) keeps request latency tails short.
    sys.setswitchinterval(0.001)

    from server.app import create_app  # noqa: PLC0415
    from server.settings import Settings  # noqa: PLC0415

    settings = Settings(data_dir=args.data_dir, config=args.config, host=args.host, port=args.port,
                        viser_port=args.viser_port or None, allow_remote=args.allow_remote)
    from drivers.lab import build_lab  # noqa: PLC0415

    # Built here, before the server starts, so a malformed config is one line naming the key (exit 2,
    # a ConfigError) rather than a failed start-up; nothing is opened yet. A missing device or
    # calibration file is not an error: the console starts and shows it (issue 19).
    # In simulation the cameras render in a child process: the console's process then carries what it
    # will on hardware, and the renderer does not compete with the operator's requests for the GIL.
    lab = build_lab(args.config, open_ports=False, require_calibration=False, sim_render_process=True)
    try:
        return _serve(args, create_app(settings, lab=lab, freeze_gc=True), uvicorn)
    finally:
        lab.close()


def _serve(args: argparse.Namespace, app, uvicorn) -> int:
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    print(f"mothership: console at http://{shown}:{args.port}/  (API docs: /docs)", flush=True)
    token_file = args.data_dir / "admin-token"
    print(f"mothership: admin token file: {token_file.resolve()} (written on first start; "
          "`mothership token create --role operator` makes more)", flush=True)
    if args.viser_port:
        print(f"mothership: 3D view at http://{shown}:{args.viser_port}/", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", ws_ping_interval=20.0)
    return 0
