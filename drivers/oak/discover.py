"""Which OAK cameras are on this machine: the USB bus's view, named by depthai where it can.

pyusb sees every device at once (state, speed, permissions), even one that depthai cannot open;
depthai knows the device ids a URL takes (``oak://<id>``) but takes seconds to search, so it is
asked only when the bus shows a camera, and its view is extra: the USB list stands alone.
"""

from __future__ import annotations

import contextlib
from typing import Any

from ringlocd.errors import ConfigError


def discover() -> list[dict[str, Any]]:
    """Every OAK camera on USB as a dict (``port_path``, ``state``, ``speed``, ``problem``, ...)
    with ``device_id`` from depthai, empty where depthai did not name it."""
    import usb.core

    from ringlocd.drivers.oak.usb import list_cameras

    try:
        cams = [c.as_dict() for c in list_cameras()]
    except usb.core.NoBackendError:
        raise ConfigError("pyusb found no libusb backend: apt-get install libusb-1.0-0") from None
    ids: dict[str, str] = {}
    if cams:
        from ringlocd.drivers.oak.camera import default_backend

        with contextlib.suppress(Exception):  # depthai's view is extra
            ids = {d.name: d.device_id for d in default_backend().list_devices()}
    for c in cams:
        c["device_id"] = ids.get(c["port_path"], "")
    return cams
