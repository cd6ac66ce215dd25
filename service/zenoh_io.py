"""Zenoh configuration for the daemon and the ops clients (eclipse-zenoh 1.x)."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from ringlocd.errors import ConfigError
from ringlocd.service.config import ZenohSettings
from ringlocd.service.queries import parameters


def _insert(conf: zenoh.Config, path: str, value: object) -> None:
    try:
        conf.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"[zenoh] {path}: {exc}") from None


def daemon_config(z: ZenohSettings) -> zenoh.Config:
    """The Zenoh config of a daemon: the optional file, then the settings on top of it."""
    try:
        conf = zenoh.Config.from_file(z.config_file) if z.config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError(f"[zenoh] config_file {z.config_file}: {exc}") from None
    _insert(conf, "mode", z.mode)
    _insert(conf, "listen/endpoints", list(z.listen))
    _insert(conf, "connect/endpoints", list(z.connect))
    _insert(conf, "scouting/multicast/enabled", z.multicast_scouting)
    for path, value in z.config.items():
        _insert(conf, path, value)
    return conf


def client_config(connect: Iterable[str], config_file: str = "") -> zenoh.Config:
    """An ops client: client mode, connecting to the given endpoints only."""
    return daemon_config(
        ZenohSettings(mode="client", listen=(), connect=tuple(connect), config_file=config_file)
    )


def query_parameters(query: zenoh.Query) -> dict[str, str]:
    """The selector's parameters (Zenoh separates them with ';'); QueryRefused for a repeated
    one (a dict of them would keep the last silently)."""
    params: Any = query.parameters  # zenoh.Parameters iterates as (key, value) pairs, repeats too
    return parameters((str(k), str(v)) for k, v in params)


# --- local sessions: the benches and the tests drive daemons on this host ------------------------
def free_local_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (for a daemon started next)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_local_client(
    port: int, wait_s: float = 0.0, alive: Callable[[], bool] = lambda: True
) -> zenoh.Session:
    """A client session to a daemon listening on 127.0.0.1:``port``; with ``wait_s``, retry
    while it is not listening yet (and ``alive()`` says its process still runs)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
        except zenoh.ZError:  # not listening yet
            if time.monotonic() >= deadline or not alive():
                raise
            time.sleep(0.3)
