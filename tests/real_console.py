"""The real console under uvicorn on 127.0.0.1 in a thread (simulated lab, a fresh data dir, a free
port): what the browser tests and the Python client's test talk to over real sockets."""

from __future__ import annotations

import threading
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

START_TIMEOUT_S = 60.0  # wall time: a busy 2-core host is slow to build the lab, the condition is not


@contextmanager
def real_console(data_dir: Path, **settings: Any) -> Iterator[str]:
    """Serve `create_app(Settings(data_dir=…, **settings))` on a free loopback port; yields its base URL
    once it answers /health and the first admin token is written (`data_dir / "admin-token"`)."""
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    # Port 0: the OS picks a free port (no race between choosing and binding).
    app = create_app(Settings(data_dir=data_dir, host="127.0.0.1", port=0, **settings))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (server.started and (data_dir / "admin-token").exists()):
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the console did not start within {START_TIMEOUT_S:g} s")
            time.sleep(0.1)
        port = server.servers[0].sockets[0].getsockname()[1]
        base_url = f"http://127.0.0.1:{port}"
        with urllib.request.urlopen(f"{base_url}/api/v1/health", timeout=5) as response:
            assert response.status == 200
        yield base_url
    finally:
        server.should_exit = True
        thread.join(20)
