"""drivers.sysfs against a sysfs tree with the kernel's layout, built in tmp_path."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from drivers.source import SourceError
from drivers.sysfs import (VideoDevice, assign_slots, list_video_devices, locate, match_slots,
                           parse_identity, query_formats)

PCI = "devices/pci0000:00/0000:00:14.0"


def add_camera(root: Path, n: int, port: str, serial: str | None, vid: str = "0C45",
               pid: str = "6366", interface: int = 0, metadata_node: int | None = None,
               name: str = "USB 2.0 Camera: USB Camera") -> None:
    """One UVC camera as the kernel shows it: USB device, interface, capture node (+ metadata node)."""
    bus, _, chain = port.partition("-")
    usb = root / PCI / f"usb{bus}"
    hops = chain.split(".")
    for i in range(len(hops)):     # usb1/1-2/1-2.3: one directory per hub hop
        usb = usb / f"{bus}-{'.'.join(hops[:i + 1])}"
    usb.mkdir(parents=True, exist_ok=True)
    (usb / "idVendor").write_text(vid + "\n")
    (usb / "idProduct").write_text(pid + "\n")
    (usb / "devpath").write_text(chain + "\n")
    (usb / "busnum").write_text(bus + "\n")
    if serial is not None:
        (usb / "serial").write_text(serial + "\n")
    iface = usb / f"{port}:1.{interface}"
    iface.mkdir(exist_ok=True)
    (iface / "bInterfaceNumber").write_text(f"{interface:02x}\n")
    cls = root / "class" / "video4linux"
    cls.mkdir(parents=True, exist_ok=True)
    for node, index in ((n, 0), (metadata_node, 1)):
        if node is None:
            continue
        vdir = iface / "video4linux" / f"video{node}"
        vdir.mkdir(parents=True)
        (vdir / "name").write_text(name + "\n")
        (vdir / "index").write_text(f"{index}\n")
        (vdir / "dev").write_text(f"81:{node}\n")
        (vdir / "device").symlink_to(f"../../../{iface.name}")
        (cls / f"video{node}").symlink_to(os.path.relpath(vdir, cls))


@pytest.fixture
def sys_root(tmp_path: Path) -> Path:
    root = tmp_path / "sys"
    # /dev/videoN numbers deliberately not in port order.
    add_camera(root, 4, "1-2.3", "EV0-CAM2", metadata_node=5)
    add_camera(root, 0, "1-2.1", "EV0-CAM0", metadata_node=1)
    add_camera(root, 2, "1-2.2", "EV0-CAM1", metadata_node=3)
    return root


def test_lists_capture_nodes_with_usb_identity(sys_root: Path, tmp_path: Path):
    devs = list_video_devices(sys_root, dev=tmp_path / "dev")
    assert devs == [
        VideoDevice(str(tmp_path / "dev/video0"), "video0", "USB 2.0 Camera: USB Camera", 0,
                    "0c45", "6366", "EV0-CAM0", "1-2.1", 0, ()),
        VideoDevice(str(tmp_path / "dev/video2"), "video2", "USB 2.0 Camera: USB Camera", 0,
                    "0c45", "6366", "EV0-CAM1", "1-2.2", 0, ()),
        VideoDevice(str(tmp_path / "dev/video4"), "video4", "USB 2.0 Camera: USB Camera", 0,
                    "0c45", "6366", "EV0-CAM2", "1-2.3", 0, ()),
    ]
    assert devs[2].usb_id == "0c45:6366"
    assert devs[2].describe() == "video4 (1-2.3, serial EV0-CAM2, 0c45:6366)"


def test_metadata_nodes_listed_when_asked(sys_root: Path):
    devs = list_video_devices(sys_root, capture_only=False, probe=False)
    assert [(d.sysname, d.index) for d in sorted(devs, key=lambda d: d.sysname)] == [
        ("video0", 0), ("video1", 1), ("video2", 0), ("video3", 1), ("video4", 0), ("video5", 1)]


def test_no_video4linux_class_is_no_devices(tmp_path: Path):
    assert list_video_devices(tmp_path / "sys") == []


def test_camera_without_serial_and_non_usb_node(tmp_path: Path):
    root = tmp_path / "sys"
    add_camera(root, 0, "3-1", None)
    # A platform (non-USB) capture device: no USB device above it.
    plat = root / "devices/platform/vivid.0/video4linux/video7"
    plat.mkdir(parents=True)
    (plat / "name").write_text("vivid-000-vid-cap\n")
    (plat / "index").write_text("0\n")
    (plat / "device").symlink_to("../..")
    (root / "class/video4linux/video7").symlink_to(os.path.relpath(plat, root / "class/video4linux"))
    devs = {d.sysname: d for d in list_video_devices(root, dev="/nonexistent")}
    assert devs["video0"].serial == "" and devs["video0"].port == "3-1"
    assert devs["video0"].describe() == "video0 (3-1, no serial, 0c45:6366)"
    v7 = devs["video7"]
    assert (v7.vendor_id, v7.port, v7.interface, v7.usb_id) == ("", "", -1, "")
    assert v7.describe() == "video7 (not USB, no serial)"


def test_query_formats_of_nodes_that_are_not_v4l2():
    assert query_formats("/nonexistent/video0") is None
    assert query_formats("/dev/null") is None       # opens, but QUERYCAP is ENOTTY


MAPPING = {"array0": {"cam0": "serial=EV0-CAM0", "cam1": "serial=EV0-CAM1",
                      "cam2": {"port": "1-2.3"}}}


def test_slots_follow_identity_not_node_numbers(sys_root: Path, tmp_path: Path):
    slots = assign_slots(list_video_devices(sys_root, probe=False), MAPPING)
    assert {c: d.sysname for c, d in slots["array0"].items()} == {
        "cam0": "video0", "cam1": "video2", "cam2": "video4"}
    # Same cameras plugged in another order on the next boot: other nodes, same slots.
    other = tmp_path / "sys2"
    add_camera(other, 0, "1-2.3", "EV0-CAM2")
    add_camera(other, 2, "1-2.2", "EV0-CAM1")
    add_camera(other, 4, "1-2.1", "EV0-CAM0")
    slots2 = assign_slots(list_video_devices(other, probe=False), MAPPING)
    assert {c: (d.sysname, d.serial) for c, d in slots2["array0"].items()} == {
        "cam0": ("video4", "EV0-CAM0"), "cam1": ("video2", "EV0-CAM1"), "cam2": ("video0", "EV0-CAM2")}


def test_missing_slot_names_slot_serial_and_fix(sys_root: Path):
    devs = list_video_devices(sys_root, probe=False)
    mapping = {"array0": {"cam0": "serial=EV0-CAM0", "cam3": "serial=EV0-CAM3"}}
    with pytest.raises(SourceError) as err:
        assign_slots(devs, mapping)
    assert str(err.value) == (
        "array0/cam3: no V4L2 capture device with serial=EV0-CAM3 (found: "
        "video0 (1-2.1, serial EV0-CAM0, 0c45:6366), video2 (1-2.2, serial EV0-CAM1, 0c45:6366), "
        "video4 (1-2.3, serial EV0-CAM2, 0c45:6366)); plug the camera in, or fix its identity "
        "in the config (see `udevadm info /dev/videoN`)")
    slots, problems = match_slots(devs, mapping)
    assert slots["array0"]["cam3"] is None and slots["array0"]["cam0"].sysname == "video0"
    assert len(problems) == 1


def test_no_devices_at_all(tmp_path: Path):
    with pytest.raises(SourceError, match=r"^array0/cam0: no V4L2 capture device with "
                                          r"port=1-2\.1 \(found: none\); plug"):
        assign_slots([], {"array0": {"cam0": "port=1-2.1"}})


def test_composite_camera_needs_interface(tmp_path: Path):
    root = tmp_path / "sys"
    add_camera(root, 0, "2-1", "STEREO1", interface=0)
    add_camera(root, 2, "2-1", "STEREO1", interface=2)
    devs = list_video_devices(root, probe=False)
    with pytest.raises(SourceError) as err:
        assign_slots(devs, {"a": {"left": "serial=STEREO1"}})
    assert str(err.value) == (
        "a/left: serial=STEREO1 matches video0 (2-1, serial STEREO1, 0c45:6366), "
        "video2 (2-1, serial STEREO1, 0c45:6366); add port= or interface= to tell them apart")
    slots = assign_slots(devs, {"a": {"left": "serial=STEREO1,interface=0",
                                      "right": "serial=STEREO1, interface=2"}})
    assert (slots["a"]["left"].sysname, slots["a"]["right"].sysname) == ("video0", "video2")


def test_one_device_cannot_fill_two_slots(sys_root: Path):
    devs = list_video_devices(sys_root, probe=False)
    with pytest.raises(SourceError) as err:
        assign_slots(devs, {"array0": {"cam0": "port=1-2.1", "cam1": "serial=EV0-CAM0"}})
    assert str(err.value) == ("array0/cam1: video0 (1-2.1, serial EV0-CAM0, 0c45:6366) is already "
                              "array0/cam0; give each slot a different serial or port")


@pytest.mark.parametrize("spec, message", [
    ("EV0-CAM0", "camera identity 'EV0-CAM0': 'EV0-CAM0' is not key=value; "
                 "use e.g. 'serial=SN03' or 'port=1-2.3'"),
    ("serail=EV0", "camera identity 'serail=EV0': unknown key(s) ['serail']; "
                   "use serial, port, interface, usb_id"),
    ("", "camera identity '' is empty; give serial= or port="),
])
def test_bad_identity_messages(spec: str, message: str):
    with pytest.raises(SourceError) as err:
        parse_identity(spec)
    assert str(err.value) == message


def test_identity_parsing():
    assert parse_identity("usb_id=0C45:6366, interface=2") == {"usb_id": "0c45:6366", "interface": 2}


def unplug(root: Path, n: int) -> None:
    """The kernel's side of pulling the cable: the class link of videoN goes."""
    (root / "class" / "video4linux" / f"video{n}").unlink()


def test_locate_finds_a_replugged_camera_under_its_new_node(sys_root: Path, tmp_path: Path):
    dev = tmp_path / "dev"
    assert locate("serial=EV0-CAM1", sys_root, dev, slot="cam1") == str(dev / "video2")
    unplug(sys_root, 2)
    with pytest.raises(SourceError) as err:
        locate("serial=EV0-CAM1", sys_root, dev, slot="cam1")
    assert str(err.value) == (
        "cam1: no V4L2 capture device with serial=EV0-CAM1 (found: "
        "video0 (1-2.1, serial EV0-CAM0, 0c45:6366), video4 (1-2.3, serial EV0-CAM2, 0c45:6366)); "
        "plug the camera in, or fix its identity in the config (see `udevadm info /dev/videoN`)")
    add_camera(sys_root, 7, "1-2.2", "EV0-CAM1")       # back, on the same port, as video7
    assert locate("serial=EV0-CAM1", sys_root, dev, slot="cam1") == str(dev / "video7")
    assert locate("port=1-2.2", sys_root, dev, slot="cam1") == str(dev / "video7")
