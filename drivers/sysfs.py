"""Finding V4L2 capture devices through sysfs, and mapping them to trocar-array camera slots.

The kernel lays a UVC camera out as::

    /sys/class/video4linux/video0 -> ../../devices/.../usb1/1-2/1-2.3/1-2.3:1.0/video4linux/video0
    video0/{name,index,dev}         index 0 is the capture node, 1 its metadata node
    video0/device -> ../../../1-2.3:1.0     the USB interface (bInterfaceNumber)
    1-2.3/{idVendor,idProduct,serial,devpath,busnum}   the USB device

/dev/videoN numbers follow plug-in order and change between boots, so slots
are matched by stable identity: the USB serial, or the port path (``1-2.3``:
bus 1, hub port 2, port 3) when the cameras of an array share a serial or have
none. `root` is ``/sys`` on a box and a temporary tree in tests.
"""
from __future__ import annotations

import fcntl
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from .source import SourceError

# VIDIOC_QUERYCAP = _IOR('V', 0, struct v4l2_capability[104]);
# VIDIOC_ENUM_FMT = _IOWR('V', 2, struct v4l2_fmtdesc[64]).
VIDIOC_QUERYCAP = 0x80685600
VIDIOC_ENUM_FMT = 0xC0405602
V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_DEVICE_CAPS = 0x80000000
V4L2_BUF_TYPE_VIDEO_CAPTURE = 1

IDENTITY_KEYS = ("serial", "port", "interface", "usb_id")


@dataclass(frozen=True)
class VideoDevice:
    """One V4L2 video node and the USB device behind it ("" / -1 where not USB or unreadable)."""

    node: str              # /dev/video0
    sysname: str           # video0
    name: str              # the driver's card name, e.g. "USB 2.0 Camera: USB Camera"
    index: int             # node index within its device: 0 = capture, 1 = UVC metadata
    vendor_id: str = ""    # 4 hex digits, lower case
    product_id: str = ""
    serial: str = ""
    port: str = ""         # USB port path, e.g. "1-2.3"
    interface: int = -1    # bInterfaceNumber of the video interface
    formats: tuple[str, ...] = ()   # capture FOURCCs from VIDIOC_ENUM_FMT, () if the node can't be opened

    @property
    def usb_id(self) -> str:
        return f"{self.vendor_id}:{self.product_id}" if self.vendor_id else ""

    def identity(self) -> dict[str, str | int]:
        return {"serial": self.serial, "port": self.port, "interface": self.interface,
                "usb_id": self.usb_id}

    def describe(self) -> str:
        """Short text for error messages: ``video0 (1-2.3, serial SN03, 0c45:6366)``."""
        bits = [self.port or "not USB", f"serial {self.serial}" if self.serial else "no serial"]
        if self.usb_id:
            bits.append(self.usb_id)
        return f"{self.sysname} ({', '.join(bits)})"


def _read(path: Path, default: str = "") -> str:
    try:
        return path.read_text(errors="replace").strip()
    except OSError:
        return default


def _usb_parents(device_link: Path) -> tuple[Path | None, Path | None]:
    """(USB interface dir, USB device dir) above a video node's `device` link, or Nones."""
    try:
        here = device_link.resolve(strict=True)
    except OSError:
        return None, None
    chain = (here, *here.parents)
    for i, d in enumerate(chain):
        if (d / "idVendor").exists():
            # The interface ("1-2.3:1.0") is the step just below the USB device on the way up.
            below = chain[i - 1] if i > 0 else None
            return (below if below is not None and ":" in below.name else None), d
    return None, None


def _interface_number(interface: Path | None) -> int:
    if interface is None:
        return -1
    raw = _read(interface / "bInterfaceNumber")
    if raw:
        return int(raw, 16)     # sysfs prints it as two hex digits
    # "1-2.3:1.0" -> configuration 1, interface 0
    _, _, conf_if = interface.name.partition(":")
    try:
        return int(conf_if.split(".")[1])
    except (IndexError, ValueError):
        return -1


def query_formats(node: str) -> tuple[bool, tuple[str, ...]] | None:
    """(is a capture node, its capture FOURCCs) by ioctl, or None when the node cannot be opened."""
    try:
        fd = os.open(node, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        cap = bytearray(104)
        fcntl.ioctl(fd, VIDIOC_QUERYCAP, cap)
        caps, device_caps = struct.unpack_from("<II", cap, 84)
        if caps & V4L2_CAP_DEVICE_CAPS:
            caps = device_caps      # the node's own caps, not the whole driver's
        capture = bool(caps & V4L2_CAP_VIDEO_CAPTURE)
        fourccs: list[str] = []
        for i in range(64) if capture else ():
            desc = bytearray(64)
            struct.pack_into("<II", desc, 0, i, V4L2_BUF_TYPE_VIDEO_CAPTURE)
            try:
                fcntl.ioctl(fd, VIDIOC_ENUM_FMT, desc)
            except OSError:
                break       # EINVAL ends the list
            (pixfmt,) = struct.unpack_from("<I", desc, 44)
            fourccs.append(pixfmt.to_bytes(4, "little").decode("ascii", "replace"))
        return capture, tuple(fourccs)
    except OSError:
        return None
    finally:
        os.close(fd)


def list_video_devices(root: str | os.PathLike = "/sys", dev: str | os.PathLike = "/dev",
                       capture_only: bool = True, probe: bool = True) -> list[VideoDevice]:
    """The V4L2 nodes under `root`/class/video4linux, sorted by USB port path then node.

    capture_only drops UVC metadata nodes (index != 0, or QUERYCAP says no
    capture when the node can be opened). probe=False skips opening nodes
    (no formats). A missing class directory means no V4L2 devices: [].
    """
    class_dir = Path(root) / "class" / "video4linux"
    if not class_dir.is_dir():
        return []
    found = []
    for entry in sorted(class_dir.iterdir()):
        if not entry.name.startswith("video"):
            continue
        index = int(_read(entry / "index", "0") or 0)
        interface, usb = _usb_parents(entry / "device")
        node = str(Path(dev) / entry.name)
        probed = query_formats(node) if probe else None
        if capture_only and (index != 0 or (probed is not None and not probed[0])):
            continue
        found.append(VideoDevice(
            node=node, sysname=entry.name, name=_read(entry / "name"), index=index,
            vendor_id=_read(usb / "idVendor").lower() if usb else "",
            product_id=_read(usb / "idProduct").lower() if usb else "",
            serial=_read(usb / "serial") if usb else "",
            port=usb.name if usb else "",
            interface=_interface_number(interface),
            formats=probed[1] if probed else (),
        ))
    found.sort(key=lambda d: (d.port, d.interface, d.sysname))
    return found


def parse_identity(spec: str | Mapping[str, str | int]) -> dict[str, str | int]:
    """A slot's identity from ``"serial=SN03"``, ``"port=1-2.3,interface=0"`` or a dict of the same keys."""
    if isinstance(spec, str):
        items = {}
        for part in filter(None, (p.strip() for p in spec.split(","))):
            key, sep, value = part.partition("=")
            if not sep:
                raise SourceError(f"camera identity {spec!r}: {part!r} is not key=value; "
                                  f"use e.g. 'serial=SN03' or 'port=1-2.3'")
            items[key.strip()] = value.strip()
    else:
        items = dict(spec)
    unknown = sorted(set(items) - set(IDENTITY_KEYS))
    if unknown or not items:
        raise SourceError(f"camera identity {spec!r}: unknown key(s) {unknown}; "
                          f"use {', '.join(IDENTITY_KEYS)}" if unknown else
                          f"camera identity {spec!r} is empty; give serial= or port=")
    if "interface" in items:
        items["interface"] = int(items["interface"])
    if "usb_id" in items:
        items["usb_id"] = str(items["usb_id"]).lower()
    return items


def _matches(device: VideoDevice, ident: Mapping[str, str | int]) -> bool:
    have = device.identity()
    return all(have[k] == v for k, v in ident.items())


def _spec_text(ident: Mapping[str, str | int]) -> str:
    return ", ".join(f"{k}={v}" for k, v in ident.items())


def match_slots(devices: Sequence[VideoDevice],
                mapping: Mapping[str, Mapping[str, str | Mapping[str, str | int]]],
                ) -> tuple[dict[str, dict[str, VideoDevice | None]], list[str]]:
    """Assign devices to slots; returns ({array: {camera: device or None}}, problems).

    mapping: ``{"array0": {"cam0": "serial=SN00", "cam1": "port=1-2.2"}}``.
    Each problem is one line naming the slot, what was looked for, what was
    found, and the fix. A device claimed by two slots is a problem of the second.
    """
    slots: dict[str, dict[str, VideoDevice | None]] = {}
    problems: list[str] = []
    claimed: dict[str, str] = {}
    seen = ", ".join(d.describe() for d in devices) or "none"
    for array, cameras in mapping.items():
        slots[array] = {}
        for camera, spec in cameras.items():
            slot = f"{array}/{camera}"
            ident = parse_identity(spec)
            hits = [d for d in devices if _matches(d, ident)]
            device = None
            if not hits:
                problems.append(f"{slot}: no V4L2 capture device with {_spec_text(ident)} "
                                f"(found: {seen}); plug the camera in, or fix its identity in the "
                                f"config (see `udevadm info /dev/videoN`)")
            elif len(hits) > 1:
                problems.append(f"{slot}: {_spec_text(ident)} matches "
                                f"{', '.join(d.describe() for d in hits)}; add port= or interface= "
                                f"to tell them apart")
            elif hits[0].sysname in claimed:
                problems.append(f"{slot}: {hits[0].describe()} is already {claimed[hits[0].sysname]}; "
                                f"give each slot a different serial or port")
            else:
                device = hits[0]
                claimed[device.sysname] = slot
            slots[array][camera] = device
    return slots, problems


def assign_slots(devices: Sequence[VideoDevice],
                 mapping: Mapping[str, Mapping[str, str | Mapping[str, str | int]]],
                 ) -> dict[str, dict[str, VideoDevice]]:
    """Like match_slots, but every slot must be filled: raises SourceError listing every problem."""
    slots, problems = match_slots(devices, mapping)
    if problems:
        raise SourceError("\n".join(problems))
    return slots  # type: ignore[return-value]


def locate(spec: str | Mapping[str, str | int], root: str | os.PathLike = "/sys",
           dev: str | os.PathLike = "/dev", slot: str = "camera") -> str:
    """The /dev node of the one capture device with identity ``spec``, looked up in sysfs now.

    A camera replugged comes back under whatever /dev/videoN the kernel gives it, so a
    reopen looks it up again instead of trying the node it had. SourceError (one line:
    what was looked for, what is plugged in, the fix) when none or several match.
    """
    devices = list_video_devices(root, dev=dev, probe=False)
    _, problems = match_slots(devices, {"array": {slot: spec}})
    if problems:
        raise SourceError(problems[0].removeprefix("array/"))
    ident = parse_identity(spec)
    return next(d.node for d in devices if _matches(d, ident))
