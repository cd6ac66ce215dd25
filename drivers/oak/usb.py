"""Movidius (OAK) devices on the USB bus, seen through pyusb: state, speed, permissions, reset.

VID 0x03e7; PID 0x2485 is an unbooted device, 0xf63b a booted one (running our pipeline), 0xf63c
the bootloader, 0xf63d a device booted from its flash. A device below SuperSpeed is a health
warning (USB2 halves the frame rate the stereo pair can deliver). Permission problems mean the
udev rule is missing.
"""

from __future__ import annotations

import errno
from dataclasses import asdict, dataclass
from typing import Any

import usb.core
import usb.util

VENDOR = 0x03E7
PRODUCTS = {0x2485: "unbooted", 0xF63B: "booted", 0xF63C: "bootloader", 0xF63D: "flash_booted"}
SPEEDS = {0: "unknown", 1: "low", 2: "full", 3: "high", 4: "super", 5: "super_plus"}
UDEV_RULE = "systemd/80-ringlocd-oak.rules"
UDEV_HINT = (
    f"install the udev rule: sudo cp {UDEV_RULE} /etc/udev/rules.d/ && "
    "sudo udevadm control --reload-rules && sudo udevadm trigger, add the service user "
    "to group 'ringloc', then re-plug the camera"
)


@dataclass(frozen=True)
class UsbCamera:
    """One Movidius device on the bus."""

    bus: int
    address: int
    port_path: str  # "1.3": the name depthai gives the device
    product_id: int
    state: str
    speed: str
    usb2: bool  # below SuperSpeed: works, but a health warning
    accessible: bool
    problem: str | None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return asdict(self)


def port_path(dev: Any) -> str:
    """``bus.port.port...``, as XLink names a USB device."""
    ports = dev.port_numbers or ((dev.port_number,) if dev.port_number else ())
    return ".".join(str(p) for p in (dev.bus, *ports))


def _access(dev: Any) -> tuple[bool, str | None]:
    """Try to read a string descriptor: that needs the device opened, i.e. permission."""
    try:
        usb.util.get_string(dev, dev.iProduct or 1)
        return True, None
    except usb.core.USBError as exc:
        if exc.errno == errno.EACCES:
            return False, f"permission denied: {UDEV_HINT}"
        return True, None  # the device answered something: access works, strings may not
    except ValueError as exc:  # pyusb turns EACCES during the langid read into this
        if "permission" in str(exc):
            return False, f"permission denied: {UDEV_HINT}"
        return True, None
    except NotImplementedError:
        return True, None


def list_cameras(backend: Any = None) -> list[UsbCamera]:
    """Every Movidius device on the bus (empty if there is none)."""
    out = []
    for dev in usb.core.find(find_all=True, idVendor=VENDOR, backend=backend) or ():
        state = PRODUCTS.get(dev.idProduct)
        if state is None:
            continue
        speed = SPEEDS.get(int(dev.speed or 0), "unknown")
        ok, problem = _access(dev)
        slow = state in ("booted", "flash_booted") and speed in ("low", "full", "high")
        if slow and problem is None:
            problem = f"running at USB {speed} speed (USB2): use a USB3 port and cable"
        out.append(
            UsbCamera(
                int(dev.bus),
                int(dev.address),
                port_path(dev),
                int(dev.idProduct),
                state,
                speed,
                slow,
                ok,
                problem,
            )
        )
    return sorted(out, key=lambda c: (c.bus, c.port_path))


def reset(path: str, backend: Any = None) -> bool:
    """USB-reset the device at port path ``path`` (a recovery step); False if it is not there."""
    for dev in usb.core.find(find_all=True, idVendor=VENDOR, backend=backend) or ():
        if port_path(dev) == path:
            dev.reset()
            return True
    return False
