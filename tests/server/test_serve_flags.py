"""`mothership serve`'s remote-access flags (issue 18): --allow-remote needs TLS (--tls-cert and
--tls-key) unless --insecure-remote says otherwise; each refusal names its flag (exit 2, one line);
the TLS files reach uvicorn, which then answers HTTPS (one real request to 127.0.0.1)."""

from __future__ import annotations

import shutil
import ssl
import subprocess
import threading
import urllib.request
from pathlib import Path

import pytest

from server.cli import build_parser, main
from server.cli_errors import CliError
from server.commands.serve import check_args, uvicorn_options
from tests.waiting import wait_for

OPENSSL = shutil.which("openssl")


@pytest.fixture(scope="module")
def tls_pair(tmp_path_factory) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and its key (PEM), made by the openssl command."""
    if OPENSSL is None:
        pytest.skip("no openssl command to make a test certificate")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run([OPENSSL, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                    "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True, timeout=60)
    return cert, key


def parse(*flags: str):
    return build_parser().parse_args(["serve", *flags])


def refusal(*flags: str) -> str:
    with pytest.raises(CliError) as refused:
        check_args(parse(*flags))
    return str(refused.value)


def test_loopback_needs_nothing_and_remote_needs_allow_remote():
    check_args(parse())
    check_args(parse("--host", "::1"))
    assert refusal("--host", "0.0.0.0").startswith("--host 0.0.0.0: not a loopback address")


def test_remote_needs_tls_unless_insecure_remote_is_given(tls_pair):
    message = refusal("--host", "0.0.0.0", "--allow-remote")
    assert message.startswith("--allow-remote") and "--tls-cert" in message and "--insecure-remote" in message
    check_args(parse("--host", "0.0.0.0", "--allow-remote", "--insecure-remote"))
    cert, key = tls_pair
    check_args(parse("--host", "0.0.0.0", "--allow-remote", "--tls-cert", str(cert), "--tls-key", str(key)))
    check_args(parse("--tls-cert", str(cert), "--tls-key", str(key)))  # HTTPS on loopback: fine too


def test_each_bad_combination_names_its_flag(tls_pair, tmp_path):
    cert, key = tls_pair
    assert refusal("--insecure-remote").startswith("--insecure-remote")
    assert refusal("--tls-cert", str(cert)).startswith("--tls-cert") and "--tls-key" in refusal("--tls-cert", str(cert))
    assert refusal("--tls-key", str(key)).startswith("--tls-key")
    assert refusal("--tls-cert", str(tmp_path / "no.pem"), "--tls-key", str(key)).startswith("--tls-cert")
    assert refusal("--tls-cert", str(cert), "--tls-key", str(tmp_path / "no.pem")).startswith("--tls-key")
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    assert refusal("--tls-cert", str(junk), "--tls-key", str(key)).startswith(f"--tls-cert {junk} / --tls-key")
    assert refusal("--host", "0.0.0.0", "--allow-remote", "--insecure-remote", "--tls-cert", str(cert),
                   "--tls-key", str(key)).startswith("--insecure-remote")


def test_the_command_line_says_it_in_one_line_with_exit_2(capsys):
    assert main(["serve", "--host", "0.0.0.0", "--allow-remote"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mothership serve: error: --allow-remote")


def test_uvicorn_serves_https_with_the_flags(tls_pair):
    import uvicorn
    from fastapi import FastAPI

    cert, key = tls_pair
    options = uvicorn_options(parse("--port", "0", "--tls-cert", str(cert), "--tls-key", str(key)))
    assert (options["ssl_certfile"], options["ssl_keyfile"]) == (str(cert), str(key))
    assert "ssl_certfile" not in uvicorn_options(parse())
    assert uvicorn_options(parse())["ws_per_message_deflate"] is False  # the event loop's work (serve.py)
    assert uvicorn_options(parse("--ws-deflate"))["ws_per_message_deflate"] is True

    app = FastAPI()

    @app.get("/hello")
    def hello() -> dict:
        return {"over": "tls"}

    server = uvicorn.Server(uvicorn.Config(app, **options))
    thread = threading.Thread(target=server.run, name="uvicorn-tls", daemon=True)
    thread.start()
    try:
        wait_for(lambda: server.started or not thread.is_alive(), timeout_s=30.0, what="uvicorn to start")
        assert server.started, "uvicorn did not start with the TLS options"
        port = server.servers[0].sockets[0].getsockname()[1]
        context = ssl.create_default_context(cafile=str(cert))
        with urllib.request.urlopen(f"https://127.0.0.1:{port}/hello", context=context, timeout=10) as response:
            assert response.status == 200 and response.read() == b'{"over":"tls"}'
        with pytest.raises(Exception):  # noqa: B017 - plain HTTP to the TLS port is not answered as HTTP
            urllib.request.urlopen(f"http://127.0.0.1:{port}/hello", timeout=10).read()
    finally:
        server.should_exit = True
        thread.join(20)
