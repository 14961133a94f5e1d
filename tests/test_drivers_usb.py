"""drivers.usb: libusb backend errors, finding an array that is not there, the trigger's requests.

There is no USB device on this machine, so the trigger talks to a stand-in that
records control transfers the way pyusb's Device.ctrl_transfer receives them.
"""
from __future__ import annotations

import struct

import pytest
import usb.core

from drivers.source import SourceError
from drivers.usb import HardwareTrigger, find_array, get_backend, list_devices, parse_usb_id


class RecordingDevice:
    """Takes ctrl_transfer calls like a pyusb Device; answers IN requests with `reply`."""

    def __init__(self, reply: bytes = b"", fail: bool = False):
        self.calls: list[tuple] = []
        self.reply, self.fail = reply, fail

    def ctrl_transfer(self, bm_request_type, b_request, w_value=0, w_index=0,
                      data_or_w_length=None, timeout=None):
        self.calls.append((bm_request_type, b_request, w_value, w_index, data_or_w_length, timeout))
        if self.fail:
            raise usb.core.USBError("Pipe error", errno=32)
        return self.reply if bm_request_type & 0x80 else 0


def test_parse_usb_id():
    assert parse_usb_id("0c45:6366") == (0x0C45, 0x6366)
    with pytest.raises(SourceError) as err:
        parse_usb_id("0c45-6366")
    assert str(err.value) == "USB id '0c45-6366' is not VID:PID in hex, e.g. '0c45:6366' (see `lsusb`)"


def test_no_libusb_backend_names_the_package():
    with pytest.raises(SourceError) as err:
        get_backend("/nonexistent/libusb-1.0.so.0")
    assert str(err.value) == ("no libusb backend for pyusb at /nonexistent/libusb-1.0.so.0: "
                              "install libusb with `sudo apt-get install libusb-1.0-0`")


def test_array_not_attached():
    backend = get_backend()          # the system's libusb-1.0 (bootstrap installs it)
    assert list_devices("f00d:beef", backend) == []
    with pytest.raises(SourceError) as err:
        find_array("f00d:beef", serial="EV0", backend=backend)
    assert str(err.value) == ("trocar array f00d:beef serial EV0 not found on USB; check its cable "
                              "and the usb_id/serial in the config "
                              "(`lsusb -d f00d:beef -v | grep iSerial`)")


def test_trigger_requests_as_documented():
    dev = RecordingDevice(reply=struct.pack("<IHBB", 1234, 3000, 1, 0))
    trig = HardwareTrigger(dev, rate_hz=30.0, interface=2)
    with trig:
        assert trig.running
        status = trig.status()
    assert not trig.running
    assert (status.pulses, status.rate_hz, status.running) == (1234, 30.0, True)
    assert dev.calls == [(0x40, 0x01, 3000, 2, b"", 500),
                         (0xC0, 0x03, 0, 2, 8, 500),
                         (0x40, 0x02, 0, 2, b"", 500)]


def test_trigger_errors():
    with pytest.raises(SourceError) as err:
        HardwareTrigger(RecordingDevice(), rate_hz=0)
    assert str(err.value) == "trigger rate 0 Hz is out of range (0, 655.35]; set the camera fps in the config"
    trig = HardwareTrigger(RecordingDevice(fail=True), rate_hz=60)
    with pytest.raises(SourceError) as err:
        trig.start()
    assert str(err.value) == ("trigger start (bmRequestType 0x40, bRequest 0x01) failed: "
                              "[Errno 32] Pipe error; if the array rejects this request its vendor's "
                              "protocol differs: subclass HardwareTrigger")
    assert not trig.running
    short = HardwareTrigger(RecordingDevice(reply=b"\x01\x02"), rate_hz=60)
    with pytest.raises(SourceError, match=r"^trigger status reply is 2 bytes, expected 8; "):
        short.status()


def test_vendor_subclass_changes_only_the_request():
    class OtherVendor(HardwareTrigger):
        def start_request(self):
            req = super().start_request()
            # This vendor wants the period in microseconds at bRequest 0x10.
            return type(req)(0x41, 0x10, round(1e6 / self.rate_hz), self.interface)

    dev = RecordingDevice()
    OtherVendor(dev, rate_hz=50).start()
    assert dev.calls == [(0x41, 0x10, 20000, 0, b"", 500)]


def test_array_triggers_start_every_array_and_undo_on_a_failure():
    from drivers.usb import ArraySpec, ArrayTriggers

    devices = {"left": RecordingDevice(), "right": RecordingDevice()}
    found = []

    def find(spec):
        found.append((spec.usb_id, spec.serial))
        if spec.name not in devices:
            raise SourceError(f"trocar array {spec.usb_id} serial {spec.serial} not found on USB")
        return devices[spec.name]

    both = ArrayTriggers([ArraySpec("left", "1d6b:0104", "L1"), ArraySpec("right", "1d6b:0104", "R1")],
                         rate_hz=30.0, find=find)
    both.start()
    assert both.running and found == [("1d6b:0104", "L1"), ("1d6b:0104", "R1")]
    assert [d.calls[0][:3] for d in devices.values()] == [(0x40, 0x01, 3000)] * 2
    both.stop()
    assert not both.running and [d.calls[-1][:2] for d in devices.values()] == [(0x40, 0x02)] * 2
    # The second array is not there: the first is stopped again, and the error names the array.
    del devices["right"]
    devices["left"].calls.clear()
    with pytest.raises(SourceError) as err:
        both.start()
    assert str(err.value) == "array right: trocar array 1d6b:0104 serial R1 not found on USB"
    assert [c[:2] for c in devices["left"].calls] == [(0x40, 0x01), (0x40, 0x02)] and not both.running
    with pytest.raises(SourceError, match="list each array under"):
        ArrayTriggers([], rate_hz=30.0)
    with pytest.raises(SourceError, match="out of range"):
        ArrayTriggers([ArraySpec("left", "1d6b:0104")], rate_hz=1000.0)
