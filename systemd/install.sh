#!/usr/bin/env bash
# Install ringlocd as a systemd service on the CT-room workstation (run as root, from a clone):
#   sudo systemd/install.sh            install or upgrade, enable and (re)start the service
#   sudo systemd/install.sh --dry-run  print what it would do
# It creates the system user "ringloc" (also the camera's udev group), a venv in /opt/ringloc,
# the unit, the udev rule and, if there is none yet, /etc/ringloc/ringlocd.toml from the example.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
run() { if [ "${DRY:-}" = 1 ]; then echo "+ $*"; else "$@"; fi; }
[ "${1:-}" = "--dry-run" ] && DRY=1
if [ "${DRY:-}" != 1 ] && [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo systemd/install.sh), or --dry-run to see the steps" >&2
  exit 1
fi
PREFIX=/opt/ringloc
run apt-get install -y -qq libusb-1.0-0 python3-venv
id ringloc >/dev/null 2>&1 || run useradd --system --no-create-home --shell /usr/sbin/nologin ringloc
run install -d -m 0755 "$PREFIX"
[ -x "$PREFIX/venv/bin/python" ] || run python3 -m venv "$PREFIX/venv"
run "$PREFIX/venv/bin/python" -m pip install -q --upgrade pip
run "$PREFIX/venv/bin/python" -m pip install -q .
run install -m 0644 README.md "$PREFIX/README.md"
run install -m 0644 systemd/ringlocd.service /etc/systemd/system/ringlocd.service
# The OpenIGTLink bridge (3D Slicer, PLUS) is optional: copied, not enabled.
run install -m 0644 systemd/ringlocd-igtl.service /etc/systemd/system/ringlocd-igtl.service
run install -m 0644 systemd/80-ringlocd-oak.rules /etc/udev/rules.d/80-ringlocd-oak.rules
run install -d -m 0750 -o root -g ringloc /etc/ringloc
[ -e /etc/ringloc/ringlocd.toml ] || run install -m 0640 -o root -g ringloc \
  systemd/ringlocd.example.toml /etc/ringloc/ringlocd.toml
run udevadm control --reload-rules
run udevadm trigger --subsystem-match=usb
run systemctl daemon-reload
run systemctl enable ringlocd.service
run systemctl restart ringlocd.service
echo "install.sh: done; edit /etc/ringloc/ringlocd.toml (source = \"oak://\"), then"
echo "            systemctl restart ringlocd; journalctl -u ringlocd -f; ringlocd status"
echo "            for 3D Slicer: systemctl enable --now ringlocd-igtl (OpenIGTLink on 127.0.0.1:18944)"
