"""The trocar array's USB side with pyusb: finding it by VID:PID (+ serial) and driving its frame trigger.

pyusb needs the libusb-1.0 shared library (Debian: ``libusb-1.0-0``); without
it every call raises ``usb.core.NoBackendError``, reported here as a SourceError
that names the package. Reading a serial number needs write access to
/dev/bus/usb/BBB/DDD, which the udev rule gives the ``easyvis`` group.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import usb.backend.libusb1
import usb.core

from .source import SourceError

LIBUSB_FIX = "install libusb with `sudo apt-get install libusb-1.0-0`"


def parse_usb_id(usb_id: str) -> tuple[int, int]:
    """``"0c45:6366"`` -> (0x0c45, 0x6366)."""
    vid, sep, pid = usb_id.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(vid, 16), int(pid, 16)
    except ValueError:
        raise SourceError(f"USB id {usb_id!r} is not VID:PID in hex, e.g. '0c45:6366' "
                          f"(see `lsusb`)") from None


def get_backend(library: str | None = None) -> Any:
    """The libusb-1.0 backend, from `library` (a path) or the system's; SourceError if unavailable."""
    backend = usb.backend.libusb1.get_backend(
        find_library=(lambda _name: library) if library else None)
    if backend is None:
        where = f" at {library}" if library else ""
        raise SourceError(f"no libusb backend for pyusb{where}: {LIBUSB_FIX}")
    return backend


@dataclass(frozen=True)
class UsbDeviceInfo:
    """What identifies a USB device: ids, serial ("" if unreadable), bus and port path ("1-2.3")."""

    vendor_id: str
    product_id: str
    serial: str
    bus: int
    address: int
    port: str

    @property
    def usb_id(self) -> str:
        return f"{self.vendor_id}:{self.product_id}"


def _serial(device: Any) -> str:
    try:
        return device.serial_number or ""
    except (ValueError, usb.core.USBError, NotImplementedError):
        # ValueError "The device has no langid": no permission to open it, or no serial.
        return ""


def device_info(device: Any) -> UsbDeviceInfo:
    ports = getattr(device, "port_numbers", None) or ()
    port = f"{device.bus}-{'.'.join(map(str, ports))}" if ports else str(device.bus)
    return UsbDeviceInfo(f"{device.idVendor:04x}", f"{device.idProduct:04x}", _serial(device),
                         int(device.bus), int(device.address), port)


def list_devices(usb_id: str, backend: Any = None) -> list[tuple[Any, UsbDeviceInfo]]:
    """Every attached device with this VID:PID, with its info, sorted by port path."""
    vid, pid = parse_usb_id(usb_id)
    try:
        devices = list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid,
                                     backend=backend))
    except usb.core.NoBackendError:
        raise SourceError(f"no libusb backend for pyusb: {LIBUSB_FIX}") from None
    pairs = [(d, device_info(d)) for d in devices]
    return sorted(pairs, key=lambda p: p[1].port)


def find_array(usb_id: str, serial: str = "", backend: Any = None) -> tuple[Any, UsbDeviceInfo]:
    """The one trocar array with this VID:PID (and serial, if given): (pyusb device, info).

    Raises SourceError when none or more than one match, listing what is attached.
    """
    pairs = list_devices(usb_id, backend)
    hits = [p for p in pairs if not serial or p[1].serial == serial]
    want = f"{usb_id}" + (f" serial {serial}" if serial else "")
    if len(hits) == 1:
        return hits[0]
    seen = ", ".join(f"{i.port} serial {i.serial or '(unreadable)'}" for _, i in pairs)
    if not hits:
        found = f" (attached with that id: {seen})" if pairs else ""
        raise SourceError(f"trocar array {want} not found on USB{found}; check its cable and "
                          f"the usb_id/serial in the config (`lsusb -d {usb_id} -v | grep iSerial`)")
    raise SourceError(f"{len(hits)} trocar arrays match {want} ({seen}); "
                      f"give the serial in the config to pick one")


@dataclass(frozen=True)
class ControlRequest:
    """One USB control transfer: setup packet fields, and the data (OUT) or the length to read (IN)."""

    bm_request_type: int
    b_request: int
    w_value: int
    w_index: int
    data_or_length: bytes | int = b""


@dataclass(frozen=True)
class TriggerStatus:
    pulses: int         # trigger pulses since start (the frame sequence the cameras see)
    rate_hz: float
    running: bool


class HardwareTrigger:
    """Starts and stops the trocar array's common frame trigger with USB vendor control requests.

    The requests assumed (the EasyVis reference array firmware; a vendor whose
    array differs subclasses this and overrides the ``*_request`` methods and
    ``parse_status``):

    ========  =============  ========  =======================  =========  ==========
    request   bmRequestType  bRequest  wValue                   wIndex     data
    ========  =============  ========  =======================  =========  ==========
    start     0x40           0x01      rate in centi-hertz      interface  none
    stop      0x40           0x02      0                        interface  none
    status    0xC0           0x03      0                        interface  8 bytes in
    ========  =============  ========  =======================  =========  ==========

    0x40 = host-to-device | vendor | device recipient; 0xC0 the device-to-host
    twin. wValue 3000 means 30.00 Hz. The status reply is little-endian
    ``<u32 pulses, u16 rate centi-Hz, u8 running, u8 reserved>``. Each pulse
    exposes every camera once; start it only after every camera streams, so
    that frame N of every camera belongs to pulse N.

    device: a pyusb Device (anything with ``ctrl_transfer``).
    rate_hz: trigger rate, 0 < rate_hz <= 655.35.
    """

    REQUEST_OUT = 0x40
    REQUEST_IN = 0xC0
    START = 0x01
    STOP = 0x02
    STATUS = 0x03
    STATUS_FORMAT = "<IHBB"

    def __init__(self, device: Any, rate_hz: float, interface: int = 0, timeout_ms: int = 500):
        if not 0 < rate_hz <= 655.35:
            raise SourceError(f"trigger rate {rate_hz} Hz is out of range (0, 655.35]; "
                              f"set the camera fps in the config")
        self.device = device
        self.rate_hz = float(rate_hz)
        self.interface = int(interface)
        self.timeout_ms = int(timeout_ms)
        self.running = False

    def start_request(self) -> ControlRequest:
        return ControlRequest(self.REQUEST_OUT, self.START, round(self.rate_hz * 100), self.interface)

    def stop_request(self) -> ControlRequest:
        return ControlRequest(self.REQUEST_OUT, self.STOP, 0, self.interface)

    def status_request(self) -> ControlRequest:
        return ControlRequest(self.REQUEST_IN, self.STATUS, 0, self.interface,
                              struct.calcsize(self.STATUS_FORMAT))

    def parse_status(self, data: bytes) -> TriggerStatus:
        size = struct.calcsize(self.STATUS_FORMAT)
        if len(data) != size:
            raise SourceError(f"trigger status reply is {len(data)} bytes, expected {size}; "
                              f"this array speaks another protocol: subclass HardwareTrigger")
        pulses, centi_hz, running, _ = struct.unpack(self.STATUS_FORMAT, bytes(data))
        return TriggerStatus(pulses, centi_hz / 100, bool(running))

    def _transfer(self, what: str, req: ControlRequest) -> Any:
        try:
            return self.device.ctrl_transfer(req.bm_request_type, req.b_request, req.w_value,
                                             req.w_index, req.data_or_length, self.timeout_ms)
        except usb.core.USBError as e:
            raise SourceError(
                f"trigger {what} (bmRequestType 0x{req.bm_request_type:02x}, bRequest "
                f"0x{req.b_request:02x}) failed: {e}; if the array rejects this request its "
                f"vendor's protocol differs: subclass HardwareTrigger") from None

    def start(self) -> None:
        self._transfer("start", self.start_request())
        self.running = True

    def stop(self) -> None:
        self._transfer("stop", self.stop_request())
        self.running = False

    def status(self) -> TriggerStatus:
        return self.parse_status(bytes(self._transfer("status", self.status_request())))

    def __enter__(self) -> "HardwareTrigger":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.running:
            self.stop()


@dataclass(frozen=True)
class ArraySpec:
    """Which trocar array to trigger: its name (for messages), VID:PID and serial ("" any)."""

    name: str
    usb_id: str
    serial: str = ""


class ArrayTriggers:
    """The frame triggers of every trocar array of a source, started and stopped together.

    Each array is looked up on USB when started (find_array), not when built, so an array
    plugged in after the daemon started is found by the source's next try. start() starts
    them in order and, if one fails, stops those it started and raises its SourceError;
    stop() stops every one running. Each array runs its own trigger: two arrays are in
    step only as far as their clocks agree, which the sync figures show (skew, drift).

    find / make: how an array is found and its trigger made (tests pass stand-ins).
    """

    def __init__(self, arrays: list[ArraySpec], rate_hz: float, backend: Any = None,
                 find=None, make=None):
        if not arrays:
            raise SourceError("hardware sync needs the trocar arrays' USB devices: list each "
                              "array under [[source.v4l2.arrays]] (name, vid, pid, serial)")
        self.arrays = list(arrays)
        self.rate_hz = float(rate_hz)
        self.backend = backend
        self._find = find or (lambda spec: find_array(spec.usb_id, spec.serial, self.backend)[0])
        self._make = make or (lambda device: HardwareTrigger(device, self.rate_hz))
        HardwareTrigger(None, self.rate_hz)         # the rate's range, checked now
        self.triggers: list[HardwareTrigger] = []
        self.running = False

    def start(self) -> None:
        started: list[HardwareTrigger] = []
        for spec in self.arrays:
            try:
                trigger = self._make(self._find(spec))
                trigger.start()
            except SourceError as e:
                for t in started:
                    try:
                        t.stop()
                    except SourceError:
                        pass
                raise SourceError(f"array {spec.name}: {e}") from None
            started.append(trigger)
        self.triggers, self.running = started, True

    def stop(self) -> None:
        errors = []
        for t in self.triggers:
            try:
                if t.running:
                    t.stop()
            except SourceError as e:
                errors.append(str(e))
        self.running = False
        if errors:
            raise SourceError("; ".join(errors))
