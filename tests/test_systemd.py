"""The systemd unit is valid, and the install script's plan is complete."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def test_systemd_analyze_verify_passes_on_the_unit(tmp_path: Path) -> None:
    assert shutil.which("systemd-analyze"), "systemd-analyze missing: ./dev test installs systemd"
    unit = (ROOT / "systemd" / "ringlocd.service").read_text()
    # verify checks that ExecStart exists: point it at this checkout's venv.
    exe = Path(sys.executable).parent / "ringlocd"
    local = tmp_path / "ringlocd.service"
    local.write_text(unit.replace("/opt/ringloc/venv/bin/ringlocd", str(exe)))
    r = subprocess.run(
        ["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert "ringlocd.service" not in r.stderr, r.stderr  # no warnings about our unit
    for line in (
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "CapabilityBoundingSet=\n",
        "DevicePolicy=closed",
        "RestrictAddressFamilies=",
        "MemoryMax=",
        "StateDirectory=ringloc",
        "User=ringloc",
    ):
        assert line in unit


def test_the_units_exposure_score_is_at_most_1_5(tmp_path: Path) -> None:
    local = tmp_path / "ringlocd.service"
    local.write_text((ROOT / "systemd" / "ringlocd.service").read_text())
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(local)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    found = re.search(r"Overall exposure level for ringlocd\.service: ([0-9.]+)", r.stdout)
    assert found, r.stdout[-500:] + r.stderr
    assert float(found.group(1)) <= 1.5, r.stdout


def test_install_dry_run_lists_every_step() -> None:
    r = subprocess.run(
        ["bash", str(ROOT / "systemd" / "install.sh"), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    for step in (
        "useradd --system",
        "pip install",
        "/etc/systemd/system/ringlocd.service",
        "80-ringlocd-oak.rules",
        "/etc/ringloc/ringlocd.toml",
        "systemctl enable",
    ):
        assert step in r.stdout
