"""Helpers to run the daemon as a subprocess and talk to it over real Zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from ringlocd.service.zenoh_io import free_local_port, open_local_client

free_port = free_local_port  # one helper for the benches and the tests


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@contextmanager
def client(port: int) -> Iterator[zenoh.Session]:
    session = open_local_client(port)
    try:
        yield session
    finally:
        session.close()


def get_json(
    session: zenoh.Session, selector: str, timeout: float = 3.0
) -> tuple[dict[str, Any] | None, str | None]:
    """(reply, None), (None, error text) or (None, None) when nobody answered."""
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes()), None
        return None, reply.err.payload.to_bytes().decode()
    return None, None


class DaemonProcess:
    """``ringlocd run`` in a subprocess, stopped with SIGTERM."""

    def __init__(
        self,
        source: str,
        camera_id: str = "cam0",
        port: int | None = None,
        connect: int | None = None,
        extra: tuple[str, ...] = (),
        module: str | None = None,
    ) -> None:
        """``module``: run ``python -m module --listen EP`` instead (a test's own daemon set-up,
        e.g. tests.faulty_pipeline_daemon) with ``extra``; ``source`` is then unused."""
        self.port = port or free_port()
        self.camera_id = camera_id
        cmd = [
            sys.executable,
            "-m",
            "ringlocd",
            "run",
            "--source",
            source,
            "--camera-id",
            camera_id,
            "--listen",
            endpoint(self.port),
            *extra,
        ]
        if module is not None:
            cmd = [sys.executable, "-m", module, "--listen", endpoint(self.port), *extra]
        if connect is not None:
            cmd += ["--connect", endpoint(connect)]
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def wait_ready(self, timeout: float = 60.0, processed: bool = True) -> dict[str, Any]:
        """Poll health until the daemon answers (and has processed a frame, if ``processed``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"daemon exited {self.proc.returncode}: "
                    f"{self.proc.stderr.read() if self.proc.stderr else ''}"
                )
            try:
                with client(self.port) as s:
                    doc, _ = get_json(s, f"ringloc/{self.camera_id}/health", timeout=1.0)
            except zenoh.ZError:  # not listening yet
                doc = None
            if doc is not None and (not processed or doc["frames"]["processed"] > 0):
                return doc
            time.sleep(0.2)
        raise AssertionError("daemon did not become ready")

    def terminate(self, timeout: float = 20.0) -> tuple[int, float, str]:
        """SIGTERM; return (exit code, seconds it took, stderr)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
            return -9, time.monotonic() - t0, err
        return self.proc.returncode, time.monotonic() - t0, err
