"""A pyusb backend (usb.backend.IBackend) with fake Movidius devices on a fake bus."""

from __future__ import annotations

import errno
from dataclasses import dataclass, field
from typing import Any

import usb.backend
import usb.core


@dataclass
class FakeUsbDevice:
    bus: int
    port_numbers: tuple[int, ...]
    idProduct: int
    speed: int  # libusb speed code: 3 = high (USB2), 4 = super
    denied: bool = False
    address: int = 5
    idVendor: int = 0x03E7
    bLength: int = 18
    bDescriptorType: int = 1
    bcdUSB: int = 0x0320
    bDeviceClass: int = 0
    bDeviceSubClass: int = 0
    bDeviceProtocol: int = 0
    bMaxPacketSize0: int = 64
    bcdDevice: int = 0x0100
    iManufacturer: int = 1
    iProduct: int = 2
    iSerialNumber: int = 3
    bNumConfigurations: int = 1
    resets: list[int] = field(default_factory=list)
    reset_fails: bool = False  # libusb's answer while the device re-enumerates

    @property
    def port_number(self) -> int:
        return self.port_numbers[-1]


class FakeUsbBackend(usb.backend.IBackend):  # type: ignore[misc]
    def __init__(self, devices: list[FakeUsbDevice]) -> None:
        self.devices = devices

    def enumerate_devices(self) -> Any:
        yield from self.devices

    def get_device_descriptor(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        return dev

    def open_device(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        if dev.denied:
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=errno.EACCES)
        return dev

    def close_device(self, handle: FakeUsbDevice) -> None:
        pass

    def ctrl_transfer(
        self,
        handle: FakeUsbDevice,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: Any,
        timeout: int,
    ) -> int:
        index = wValue & 0xFF
        if index == 0:
            payload = bytes([4, 3, 0x09, 0x04])  # one language: en-US
        else:
            text = "Movidius MyriadX".encode("utf-16-le")
            payload = bytes([2 + len(text), 3]) + text
        n = min(len(data), len(payload))
        data[:n] = type(data)("B", payload[:n])  # pyusb passes an array.array to fill
        return n

    def reset_device(self, handle: FakeUsbDevice) -> None:
        handle.resets.append(1)
        if handle.reset_fails:
            raise usb.core.USBError("Entity not found", errno=errno.ENODEV)
