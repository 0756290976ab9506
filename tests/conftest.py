"""Suite-wide fixtures."""

from __future__ import annotations

import os
import socket
import threading

import pytest


@pytest.fixture(autouse=True, scope="session")
def _private_config_home(tmp_path_factory):
    """No test may create the site pseudonym key (or any config) in the real home folder."""
    old = os.environ.get("XDG_CONFIG_HOME")
    os.environ["XDG_CONFIG_HOME"] = str(tmp_path_factory.mktemp("xdg-config"))
    yield
    if old is None:
        os.environ.pop("XDG_CONFIG_HOME", None)
    else:
        os.environ["XDG_CONFIG_HOME"] = old


@pytest.fixture
def silent_port():
    """A port on 127.0.0.1 that accepts connections and never answers (a hung or foreign
    service, or a scheduler that stopped responding)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    held, stop = [], threading.Event()

    def serve():
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except OSError:
                pass

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield srv.getsockname()[1]
    stop.set()
    t.join()
    for c in held:
        c.close()
    srv.close()
