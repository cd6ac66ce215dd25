"""Security examples work: the ACL keeps the UI from steering, TLS keeps strangers out."""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from ringlocd.service.zenoh_io import client_config

from .daemon_util import DaemonProcess, free_port, get_json

pytestmark = pytest.mark.slow
ROOT = Path(__file__).parents[1]
SIM = "sim://?seed=61&rings=1&clock=virtual"


def _client(
    port: int,
    user: str | None = None,
    password: str = "",
    tls: dict[str, object] | None = None,
    scheme: str = "tcp",
) -> zenoh.Session:
    conf = client_config([f"{scheme}/127.0.0.1:{port}"])
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    for k, v in (tls or {}).items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return zenoh.open(conf)


def _until_ready(open_session: object, camera: str = "cam0", timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open_session() as s:  # type: ignore[operator]
                doc, _ = get_json(s, f"ringloc/{camera}/health", timeout=1.0)
                if doc is not None and doc["frames"]["processed"] > 0:
                    return
        except zenoh.ZError:
            pass
        time.sleep(0.3)
    raise AssertionError("daemon not ready")


def test_acl_lets_the_ui_watch_but_only_ops_change_the_mode(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("ops:ops-secret\nnav-ui:ui-secret\n")
    acl = (ROOT / "systemd" / "zenoh" / "acl.json5").read_text()
    acl_file = tmp_path / "acl.json5"
    acl_file.write_text(acl.replace("/etc/ringloc/zenoh-users.txt", str(users)))
    toml = tmp_path / "ringlocd.toml"
    toml.write_text(f'[zenoh]\nconfig_file = "{acl_file}"\n')
    d = DaemonProcess(SIM, extra=("--config", str(toml)))
    try:
        _until_ready(lambda: _client(d.port, "ops", "ops-secret"))
        with (
            _client(d.port, "nav-ui", "ui-secret") as ui,
            _client(d.port, "nav-ui", "ui-secret") as other_ui,  # a second UI, or a rogue one
            _client(d.port, "ops", "ops-secret") as ops,
        ):
            inbox: queue.Queue[bytes] = queue.Queue()
            sub = ui.declare_subscriber(
                "ringloc/*/poses", lambda x: inbox.put(x.payload.to_bytes())
            )
            assert json.loads(inbox.get(timeout=20))["camera_id"] == "cam0"  # the UI sees poses
            # Neither ops nor another UI session may speak for the camera: their puts never reach
            # the UI, and a queryable ops declares on health never answers it. (A session's own
            # puts reach its own subscribers inside it, without the network: not a spoof.)
            fake_health = ops.declare_queryable(
                "ringloc/cam0/health", lambda q: q.reply(q.key_expr, b'{"state": "spoofed"}')
            )
            for who, session in (("ops", ops), ("ui", other_ui)):
                for leaf in ("poses", "health", "latency", "preview"):
                    session.put(f"ringloc/cam0/{leaf}", json.dumps({"spoofed_by": who}).encode())
            time.sleep(2.0)  # the daemon publishes a pose or two meanwhile
            got = []
            while not inbox.empty():
                got.append(json.loads(inbox.get()))
            assert got and all("spoofed_by" not in m and m["camera_id"] == "cam0" for m in got)
            answers = [
                json.loads(r.ok.payload.to_bytes())
                for r in ui.get("ringloc/cam0/health", timeout=3.0)
                if r.ok is not None
            ]
            assert answers and all(a.get("state") != "spoofed" for a in answers)
            fake_health.undeclare()
            sub.undeclare()
            health, _ = get_json(ui, "ringloc/cam0/health")
            assert health is not None and health["state"] in ("ok", "degraded")
            denied, err = get_json(ui, "ringloc/cam0/mode?set=dynamic_fast")
            assert denied is None and err is None  # dropped by the ACL: no answer at all
            mode, _ = get_json(ops, "ringloc/cam0/mode")
            assert mode is not None and mode["mode"] == "static_balance"  # unchanged
            changed, _ = get_json(ops, "ringloc/cam0/mode?set=static_fast")
            assert changed is not None and changed["mode"] == "static_fast"
        with pytest.raises(zenoh.ZError):
            _client(d.port)  # no credentials: the session is refused
        with pytest.raises(zenoh.ZError):
            _client(d.port, "nav-ui", "wrong")
        code, _, _ = d.terminate()
        assert code == 0
    finally:
        if d.proc.poll() is None:
            d.proc.kill()


def _certs(out: Path) -> None:
    """A test CA, a server certificate for 127.0.0.1 and a client certificate (openssl CLI)."""

    def run(*cmd: str) -> None:
        subprocess.run(cmd, cwd=out, check=True, capture_output=True, timeout=60)

    def key(name: str) -> None:
        run(
            "openssl",
            "genpkey",
            "-algorithm",
            "EC",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-out",
            f"{name}.key",
        )

    key("ca")
    run(
        "openssl",
        "req",
        "-x509",
        "-new",
        "-key",
        "ca.key",
        "-sha256",
        "-days",
        "2",
        "-subj",
        "/CN=ringloc-test-ca",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        "-out",
        "ca.pem",
    )
    for name, cn, ext in (
        (
            "server",
            "localhost",
            "extendedKeyUsage=serverAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1",
        ),
        ("client", "ops", "extendedKeyUsage=clientAuth"),
    ):
        key(name)
        run(
            "openssl",
            "req",
            "-new",
            "-key",
            f"{name}.key",
            "-subj",
            f"/CN={cn}",
            "-out",
            f"{name}.csr",
        )
        (out / f"{name}.ext").write_text("basicConstraints=critical,CA:FALSE\n" + ext + "\n")
        run(
            "openssl",
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-days",
            "2",
            "-sha256",
            "-extfile",
            f"{name}.ext",
            "-out",
            f"{name}.pem",
        )


def test_mtls_admits_only_clients_with_the_ca_and_a_signed_certificate(tmp_path: Path) -> None:
    assert shutil.which("openssl"), "openssl missing: ./dev test installs it"
    _certs(tmp_path)
    tls = (ROOT / "systemd" / "zenoh" / "tls.json5").read_text()
    tls_file = tmp_path / "tls.json5"
    tls_file.write_text(tls.replace("/etc/ringloc/tls", str(tmp_path)))
    toml = tmp_path / "ringlocd.toml"
    toml.write_text(f'[zenoh]\nconfig_file = "{tls_file}"\n')
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ringlocd",
            "run",
            "--source",
            SIM,
            "--config",
            str(toml),
            "--listen",
            f"tls/127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    good = {
        "root_ca_certificate": str(tmp_path / "ca.pem"),
        "connect_certificate": str(tmp_path / "client.pem"),
        "connect_private_key": str(tmp_path / "client.key"),
        "enable_mtls": True,
    }
    try:
        _until_ready(lambda: _client(port, tls=good, scheme="tls"))
        client_file = tmp_path / "client.json5"
        client_file.write_text(json.dumps({"transport": {"link": {"tls": good}}}))
        ok = subprocess.run(
            [
                sys.executable,
                "-m",
                "ringlocd",
                "status",
                "--connect",
                f"tls/127.0.0.1:{port}",
                "--zenoh-config",
                str(client_file),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert ok.returncode == 0 and "ringlocd cam0: ok" in ok.stdout, ok.stderr
        for bad in (
            {},
            {"root_ca_certificate": good["root_ca_certificate"]},
            {k: v for k, v in good.items() if k != "enable_mtls"},
        ):
            with pytest.raises(zenoh.ZError):
                _client(port, tls=bad, scheme="tls")  # no CA, or no client certificate sent
        with pytest.raises(zenoh.ZError):
            _client(port, scheme="tcp")  # plain TCP on the TLS port
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    assert proc.returncode == 0
