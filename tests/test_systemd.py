"""The systemd unit is valid, and the install script's plan is complete."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


HARDENING = (
    "Restart=on-failure",
    "NoNewPrivileges=yes",
    "ProtectSystem=strict",
    "CapabilityBoundingSet=\n",
    "DevicePolicy=closed",
    "RestrictAddressFamilies=",
    "MemoryMax=",
    "User=ringloc",
    "SystemCallFilter=~@privileged @resources",
    "IPAddressDeny=any",
)
# The daemon's own duties; the OpenIGTLink bridge has no camera and no sd_notify.
OWN = {
    "ringlocd.service": ("Type=notify", "WatchdogSec=", "StateDirectory=ringloc"),
    "ringlocd-igtl.service": ("Type=exec", "PrivateDevices=yes", "ringlocd igtl"),
}


@pytest.mark.parametrize("name", sorted(OWN))
def test_systemd_analyze_verify_passes_on_the_unit(tmp_path: Path, name: str) -> None:
    assert shutil.which("systemd-analyze"), "systemd-analyze missing: ./dev test installs systemd"
    unit = (ROOT / "systemd" / name).read_text()
    # verify checks that ExecStart exists: point it at this checkout's venv.
    exe = Path(sys.executable).parent / "ringlocd"
    local = tmp_path / name
    local.write_text(unit.replace("/opt/ringloc/venv/bin/ringlocd", str(exe)))
    r = subprocess.run(
        ["systemd-analyze", "verify", str(local)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert name not in r.stderr, r.stderr  # no warnings about our unit
    for line in HARDENING + OWN[name]:
        assert line in unit, line


@pytest.mark.parametrize("name", sorted(OWN))
def test_the_units_exposure_score_is_at_most_1_5(tmp_path: Path, name: str) -> None:
    local = tmp_path / name
    local.write_text((ROOT / "systemd" / name).read_text())
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(local)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    found = re.search(rf"Overall exposure level for {re.escape(name)}: ([0-9.]+)", r.stdout)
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
        "/etc/systemd/system/ringlocd-igtl.service",
        "80-ringlocd-oak.rules",
        "/etc/ringloc/ringlocd.toml",
        "systemctl enable",
    ):
        assert step in r.stdout
