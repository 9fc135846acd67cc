"""`mothership serve`: the operator console — FastAPI on uvicorn plus the viser 3D view (issue 6).

    mothership serve [--config FILE] [--data-dir DIR] [--host 127.0.0.1] [--port 8000]
                     [--viser-port 8080] [--allow-remote] [--tls-cert FILE --tls-key FILE]
                     [--insecure-remote]

Builds the devices from config (simulation by default), prints the URL and where the admin token
is. It listens on loopback only unless --allow-remote is given: the console moves a robot. Listening
beyond loopback also needs TLS (--tls-cert and --tls-key, PEM files handed to uvicorn; the cookie is
then Secure), unless --insecure-remote says explicitly that the tokens may cross the network in clear
(e.g. a TLS-terminating reverse proxy on another machine of a closed network: README, "Remote access").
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
                             "with a token); needs --tls-cert/--tls-key or --insecure-remote")
    parser.add_argument("--tls-cert", type=Path, default=None, help="serve HTTPS: the certificate chain (PEM)")
    parser.add_argument("--tls-key", type=Path, default=None, help="serve HTTPS: the certificate's private key (PEM)")
    parser.add_argument("--insecure-remote", action="store_true",
                        help="with --allow-remote, serve plain HTTP beyond loopback (tokens and cookies in clear: "
                             "only behind a TLS proxy or on a closed network)")
    parser.add_argument("--ws-deflate", action="store_true",
                        help="compress the WebSocket messages (per-message deflate): for pages on a slow link; "
                             "it costs the event loop ~1 ms per message and page (default: off)")
    parser.set_defaults(handler=run)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_tls(args: argparse.Namespace) -> None:
    """--tls-cert and --tls-key together, readable, and a certificate and key that belong together."""
    cert, key = getattr(args, "tls_cert", None), getattr(args, "tls_key", None)
    if cert is None and key is None:
        return
    if cert is None:
        raise CliError("--tls-key: given without --tls-cert; HTTPS needs both (the certificate chain and its key)")
    if key is None:
        raise CliError("--tls-cert: given without --tls-key; HTTPS needs both (the certificate chain and its key)")
    for flag, path in (("--tls-cert", cert), ("--tls-key", key)):
        if not path.is_file():
            raise CliError(f"{flag} {path}: no such file")
        try:
            path.open("rb").close()
        except OSError as error:
            raise CliError(f"{flag} {path}: cannot be read ({error.strerror})") from None
    import ssl  # noqa: PLC0415

    def no_passphrase() -> bytes:  # OpenSSL would otherwise ask on the terminal
        raise CliError(f"--tls-key {key}: encrypted with a passphrase; give the key unencrypted (mode 0600)")

    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(str(cert), str(key), password=no_passphrase)
    except ssl.SSLError as error:
        raise CliError(f"--tls-cert {cert} / --tls-key {key}: not a PEM certificate and its private key "
                       f"({error.reason or error})") from None


def check_args(args: argparse.Namespace) -> None:
    """Every check of the flags, before anything is built; CliError naming the flag."""
    remote = not is_loopback(args.host)
    if remote and not args.allow_remote:
        raise CliError(f"--host {args.host}: not a loopback address; the console moves a robot, so listening "
                       "beyond this machine needs --allow-remote")
    if args.insecure_remote and not args.allow_remote:
        raise CliError("--insecure-remote: only means something with --allow-remote (it allows plain HTTP "
                       "beyond loopback)")
    check_tls(args)
    tls = args.tls_cert is not None
    if remote and not tls and not args.insecure_remote:
        raise CliError(f"--allow-remote: listening on {args.host} sends tokens over the network, so it needs TLS: "
                       "give --tls-cert FILE --tls-key FILE, or --insecure-remote to serve plain HTTP anyway "
                       "(behind a TLS reverse proxy; README, \"Remote access\")")
    if tls and args.insecure_remote:
        raise CliError("--insecure-remote: contradicts --tls-cert/--tls-key (this serves HTTPS); drop one")
    for name, port in (("--port", args.port), ("--viser-port", args.viser_port)):
        if not 0 <= port <= 65535:
            raise CliError(f"{name} {port}: expected 0–65535")


def uvicorn_options(args: argparse.Namespace) -> dict:
    """What `_serve` hands uvicorn.run beside the app (TLS when --tls-cert/--tls-key are given)."""
    # No per-message deflate on the WebSockets unless asked (--ws-deflate): every state message (~11 kB,
    # 10 a second) was compressed once per open page, on the event loop — 70 % of the loop's work with
    # twenty dashboards (py-spy on the soak bench's serve), and that burst after each message was the tail
    # of every request queued behind it. Uncompressed a page takes ~110 kB/s: nothing on a parlour's LAN;
    # a remote page on a slow link can have it compressed.
    options = {"host": args.host, "port": args.port, "log_level": "warning", "ws_ping_interval": 20.0,
               "ws_per_message_deflate": bool(getattr(args, "ws_deflate", False))}
    if args.tls_cert is not None:
        options.update(ssl_certfile=str(args.tls_cert), ssl_keyfile=str(args.tls_key))
    return options


def run(args: argparse.Namespace) -> int:
    check_args(args)
    if args.config is not None and not args.config.exists():
        from drivers.config_files import resolve_config_path  # noqa: PLC0415 - accepts names in config/

        resolve_config_path(args.config)  # raises ConfigError naming the file
    import sys  # noqa: PLC0415

    import uvicorn  # noqa: PLC0415 - heavy; only for this command

    from server.malloc_tuning import tune_malloc  # noqa: PLC0415

    tune_malloc()  # before the console's threads start: frames in their own mappings (malloc_tuning.py)

    # The event loop shares the GIL with the grabber, the state sampler and (in simulation) the
    # twins and the renderer; a 1 ms switch interval (default 5) keeps request latency tails short.
    sys.setswitchinterval(0.001)

    from server.app import create_app  # noqa: PLC0415
    from server.settings import Settings  # noqa: PLC0415

    # An HTTPS console's cookie is Secure (never sent over HTTP); otherwise MOTHERSHIP_COOKIE_SECURE decides
    # (true behind a TLS reverse proxy).
    secure = {"cookie_secure": True} if args.tls_cert is not None else {}
    settings = Settings(data_dir=args.data_dir, config=args.config, host=args.host, port=args.port,
                        viser_port=args.viser_port or None, allow_remote=args.allow_remote, **secure)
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
    scheme = "https" if args.tls_cert is not None else "http"
    print(f"mothership: console at {scheme}://{shown}:{args.port}/  (API docs: /docs)", flush=True)
    if args.insecure_remote:
        print(f"mothership: --insecure-remote: plain HTTP on {args.host}; tokens cross the network in clear",
              flush=True)
    token_file = args.data_dir / "admin-token"
    print(f"mothership: admin token file: {token_file.resolve()} (written on first start; "
          "`mothership token create --role operator` makes more)", flush=True)
    if args.viser_port:
        print(f"mothership: 3D view at http://{shown}:{args.viser_port}/", flush=True)
    uvicorn.run(app, **uvicorn_options(args))
    return 0
