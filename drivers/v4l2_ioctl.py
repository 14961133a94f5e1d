"""V4L2 streaming I/O by ioctl: the structs as pure pack/unpack functions, and a thin device.

OpenCV's capture hides the buffer the driver hands back; this reads it: VIDIOC_DQBUF gives
each frame's own ``sequence`` (the driver's count since STREAMON, gaps = frames it dropped)
and ``timestamp`` (for UVC: CLOCK_MONOTONIC at the start of exposure, flagged so).

Written over ``fcntl.ioctl`` and ``struct`` instead of a binding (``linuxpy`` is on PyPI and
reads the same buffers) because the few structs a capture needs are small, their layout is
fixed kernel ABI, and every decision here is then a pure function on bytes, tested against
bytes the kernel's own ``linux/videodev2.h`` lays out (tests/data/v4l2_structs.c): nothing
new to install on a box, nothing that needs a camera to test.

Layout: the 64-bit Linux ABI (x86-64, aarch64), where ``struct v4l2_buffer`` is 88 bytes
(its ``struct timeval`` is two 64-bit longs). A 32-bit userland lays it out otherwise:
``Device`` refuses to open there and names the ``opencv`` backend instead.

The device itself, only the system calls in order, is drivers/v4l2_device.py; what a buffer
means (its time on the monotonic clock, the frames it skipped) is ``buffer_capture_ns`` and
``SequenceTracker`` here.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

# --------------------------------------------------------------------------- ioctl numbers
_IOC_WRITE, _IOC_READ = 1, 2


def _ioc(direction: int, nr: int, size: int, kind: str = "V") -> int:
    """The kernel's _IOC(dir, type, nr, size) (asm-generic/ioctl.h: nr 8 bits, type 8, size 14, dir 2)."""
    return (direction << 30) | (size << 16) | (ord(kind) << 8) | nr


BUFFER_SIZE = 88            # sizeof(struct v4l2_buffer), LP64
REQBUFS_SIZE = 20           # sizeof(struct v4l2_requestbuffers)
FORMAT_SIZE = 208           # sizeof(struct v4l2_format): a u32, then a 200-byte union aligned to 8
STREAMPARM_SIZE = 204       # sizeof(struct v4l2_streamparm)
CAPABILITY_SIZE = 104       # sizeof(struct v4l2_capability)
CONTROL_SIZE = 8            # sizeof(struct v4l2_control)

VIDIOC_QUERYCAP = _ioc(_IOC_READ, 0, CAPABILITY_SIZE)
VIDIOC_G_FMT = _ioc(_IOC_READ | _IOC_WRITE, 4, FORMAT_SIZE)
VIDIOC_S_FMT = _ioc(_IOC_READ | _IOC_WRITE, 5, FORMAT_SIZE)
VIDIOC_REQBUFS = _ioc(_IOC_READ | _IOC_WRITE, 8, REQBUFS_SIZE)
VIDIOC_QUERYBUF = _ioc(_IOC_READ | _IOC_WRITE, 9, BUFFER_SIZE)
VIDIOC_QBUF = _ioc(_IOC_READ | _IOC_WRITE, 15, BUFFER_SIZE)
VIDIOC_DQBUF = _ioc(_IOC_READ | _IOC_WRITE, 17, BUFFER_SIZE)
VIDIOC_STREAMON = _ioc(_IOC_WRITE, 18, 4)
VIDIOC_STREAMOFF = _ioc(_IOC_WRITE, 19, 4)
VIDIOC_G_PARM = _ioc(_IOC_READ | _IOC_WRITE, 21, STREAMPARM_SIZE)
VIDIOC_S_PARM = _ioc(_IOC_READ | _IOC_WRITE, 22, STREAMPARM_SIZE)
VIDIOC_S_CTRL = _ioc(_IOC_READ | _IOC_WRITE, 28, CONTROL_SIZE)

# --------------------------------------------------------------------------- constants
BUF_TYPE_VIDEO_CAPTURE = 1
MEMORY_MMAP = 1
FIELD_NONE = 1
CAP_VIDEO_CAPTURE = 0x00000001
CAP_STREAMING = 0x04000000
CAP_DEVICE_CAPS = 0x80000000

BUF_FLAG_MAPPED = 0x0001
BUF_FLAG_QUEUED = 0x0002
BUF_FLAG_DONE = 0x0004
BUF_FLAG_ERROR = 0x0040
BUF_FLAG_TIMESTAMP_MASK = 0xE000
BUF_FLAG_TIMESTAMP_UNKNOWN = 0x0000
BUF_FLAG_TIMESTAMP_MONOTONIC = 0x2000
BUF_FLAG_TIMESTAMP_COPY = 0x4000
BUF_FLAG_TSTAMP_SRC_MASK = 0x70000
BUF_FLAG_TSTAMP_SRC_EOF = 0x00000
BUF_FLAG_TSTAMP_SRC_SOE = 0x10000

CID_EXPOSURE_AUTO = 0x009A0901
CID_EXPOSURE_ABSOLUTE = 0x009A0902      # in 100 us units
CID_GAIN = 0x00980913
EXPOSURE_MANUAL = 1

MAX_TIMESTAMP_AGE_NS = 5_000_000_000    # older than this, a buffer time is on some other clock


def fourcc_code(fourcc: str) -> int:
    """``"MJPG"`` -> v4l2_fourcc('M','J','P','G') (little-endian bytes)."""
    if len(fourcc) != 4:
        raise ValueError(f"a fourcc is 4 characters, got {fourcc!r}")
    return int.from_bytes(fourcc.encode("ascii"), "little")


def fourcc_text(code: int) -> str:
    return code.to_bytes(4, "little").decode("ascii", "replace")


# --------------------------------------------------------------------------- struct v4l2_buffer
# index, type, bytesused, flags, field, (pad), timeval{sec, usec}, timecode{type, flags,
# frames, seconds, minutes, hours, userbits[4]}, sequence, memory, m (union: u32 offset /
# unsigned long userptr / pointer / s32 fd; 8 bytes), length, reserved2, request_fd, (pad).
_BUFFER = struct.Struct("<IIIII4xqqIIBBBB4sIIQIIi4x")
assert _BUFFER.size == BUFFER_SIZE


@dataclass(frozen=True)
class Buffer:
    """One struct v4l2_buffer (single-planar, MMAP): what QUERYBUF and DQBUF hand back."""

    index: int
    type: int = BUF_TYPE_VIDEO_CAPTURE
    bytesused: int = 0
    flags: int = 0
    field: int = 0
    tv_sec: int = 0
    tv_usec: int = 0
    sequence: int = 0           # the driver's frame count since STREAMON (u32)
    memory: int = MEMORY_MMAP
    offset: int = 0             # m.offset: where to mmap this buffer
    length: int = 0             # the buffer's size

    @property
    def timestamp_ns(self) -> int:
        return self.tv_sec * 1_000_000_000 + self.tv_usec * 1_000

    @property
    def clock(self) -> str:
        """Which clock the timestamp is on: "monotonic", "copy" or "unknown"."""
        return {BUF_FLAG_TIMESTAMP_MONOTONIC: "monotonic",
                BUF_FLAG_TIMESTAMP_COPY: "copy"}.get(self.flags & BUF_FLAG_TIMESTAMP_MASK, "unknown")

    @property
    def start_of_exposure(self) -> bool:
        """True: stamped at the start of exposure (UVC); False: at the end of the frame."""
        return self.flags & BUF_FLAG_TSTAMP_SRC_MASK == BUF_FLAG_TSTAMP_SRC_SOE

    @property
    def error(self) -> bool:
        """The driver says the data may be corrupt (V4L2_BUF_FLAG_ERROR)."""
        return bool(self.flags & BUF_FLAG_ERROR)


def pack_buffer(buf: Buffer) -> bytearray:
    """The 88 bytes of a struct v4l2_buffer (what QBUF, QUERYBUF and DQBUF are passed)."""
    out = bytearray(BUFFER_SIZE)
    _BUFFER.pack_into(out, 0, buf.index, buf.type, buf.bytesused, buf.flags, buf.field,
                      buf.tv_sec, buf.tv_usec, 0, 0, 0, 0, 0, 0, b"\0" * 4, buf.sequence,
                      buf.memory, buf.offset, buf.length, 0, 0)
    return out


def unpack_buffer(raw: bytes | bytearray | memoryview) -> Buffer:
    if len(raw) != BUFFER_SIZE:
        raise ValueError(f"a struct v4l2_buffer is {BUFFER_SIZE} bytes, got {len(raw)}")
    (index, type_, used, flags, field_, sec, usec, _tc_type, _tc_flags, _f, _s, _m, _h, _ub,
     sequence, memory, m, length, _r2, _req) = _BUFFER.unpack_from(raw)
    # m is a union: for MMAP its first 4 bytes are the offset (little-endian: the low half).
    offset = m & 0xFFFFFFFF if memory == MEMORY_MMAP else m
    return Buffer(index, type_, used, flags, field_, sec, usec, sequence, memory, offset, length)


def queue_request(index: int) -> bytearray:
    """The struct QBUF and QUERYBUF take: only index, type and memory are set."""
    return pack_buffer(Buffer(index))


def dequeue_request() -> bytearray:
    """The struct DQBUF takes: type and memory set; the driver fills in the rest."""
    return pack_buffer(Buffer(0))


# --------------------------------------------------------------------------- the other structs
_REQBUFS = struct.Struct("<IIIIB3x")
assert _REQBUFS.size == REQBUFS_SIZE


def pack_requestbuffers(count: int, type_: int = BUF_TYPE_VIDEO_CAPTURE,
                        memory: int = MEMORY_MMAP) -> bytearray:
    out = bytearray(REQBUFS_SIZE)
    _REQBUFS.pack_into(out, 0, count, type_, memory, 0, 0)
    return out


def unpack_requestbuffers(raw: bytes | bytearray) -> int:
    """The count of buffers the driver allocated (it may give fewer or more than asked)."""
    return _REQBUFS.unpack_from(raw)[0]


_PIX = struct.Struct("<IIIIII")      # width, height, pixelformat, field, bytesperline, sizeimage


@dataclass(frozen=True)
class PixFormat:
    width: int
    height: int
    fourcc: str
    field: int = FIELD_NONE
    bytesperline: int = 0
    sizeimage: int = 0


def pack_format(fmt: PixFormat, type_: int = BUF_TYPE_VIDEO_CAPTURE) -> bytearray:
    """struct v4l2_format with fmt.pix set (the union starts at byte 8: it holds pointers)."""
    out = bytearray(FORMAT_SIZE)
    struct.pack_into("<I", out, 0, type_)
    _PIX.pack_into(out, 8, fmt.width, fmt.height, fourcc_code(fmt.fourcc), fmt.field,
                   fmt.bytesperline, fmt.sizeimage)
    return out


def unpack_format(raw: bytes | bytearray) -> PixFormat:
    w, h, code, field_, bpl, size = _PIX.unpack_from(raw, 8)
    return PixFormat(w, h, fourcc_text(code), field_, bpl, size)


def pack_streamparm(fps: float, type_: int = BUF_TYPE_VIDEO_CAPTURE) -> bytearray:
    """struct v4l2_streamparm asking for ``fps``: timeperframe = 1000 / (fps * 1000) s."""
    out = bytearray(STREAMPARM_SIZE)
    num, den = (1, int(fps)) if float(fps).is_integer() else (1000, round(fps * 1000))
    struct.pack_into("<I", out, 0, type_)
    struct.pack_into("<II", out, 12, num, den)     # parm.capture.timeperframe
    return out


def unpack_streamparm(raw: bytes | bytearray) -> float:
    """The frame rate a struct v4l2_streamparm says (0.0 if the driver left it unset)."""
    num, den = struct.unpack_from("<II", raw, 12)
    return den / num if num else 0.0


def pack_control(cid: int, value: int) -> bytearray:
    return bytearray(struct.pack("<Ii", cid, int(value)))


def unpack_capability(raw: bytes | bytearray) -> tuple[str, str, int]:
    """(driver, card, the node's capabilities) of a struct v4l2_capability."""
    driver = bytes(raw[0:16]).split(b"\0", 1)[0].decode("ascii", "replace")
    card = bytes(raw[16:48]).split(b"\0", 1)[0].decode("utf-8", "replace")
    caps, device_caps = struct.unpack_from("<II", raw, 84)
    return driver, card, device_caps if caps & CAP_DEVICE_CAPS else caps


# --------------------------------------------------------------------------- what a buffer means
def to_monotonic_ns(t_ns: int, mono_now_ns: int, real_now_ns: int,
                    max_age_ns: int = MAX_TIMESTAMP_AGE_NS) -> int | None:
    """A buffer time of unknown clock, in ns, on CLOCK_MONOTONIC: as it is when it is a plausible
    monotonic time (not in the future, at most max_age_ns old), moved by the clocks' current
    offset when it is a plausible CLOCK_REALTIME one (old drivers), else None."""
    if t_ns <= 0:
        return None
    if 0 <= mono_now_ns - t_ns <= max_age_ns:
        return t_ns
    if 0 <= real_now_ns - t_ns <= max_age_ns:
        return t_ns - (real_now_ns - mono_now_ns)
    return None


def buffer_capture_ns(buf: Buffer, mono_now_ns: int, real_now_ns: int) -> int | None:
    """The monotonic capture time of a dequeued buffer, ns; None when it carries none usable.

    A buffer flagged TIMESTAMP_MONOTONIC (UVC, every modern capture driver) is on the clock of
    time.monotonic_ns as it is, however old; one flagged otherwise is placed by
    ``to_monotonic_ns``. mono_now_ns / real_now_ns: both clocks read just after DQBUF.
    """
    t = buf.timestamp_ns
    if t <= 0:
        return None
    if buf.clock == "monotonic":
        return t if t <= mono_now_ns else None
    return to_monotonic_ns(t, mono_now_ns, real_now_ns)


class SequenceTracker:
    """The driver's u32 buffer sequence, unwrapped, and the frames it skipped.

    ``update(raw)`` gives the camera's frame number (gaps kept: frame N of every triggered
    camera is pulse N) and counts the frames between it and the one before in ``dropped``.
    A sequence that goes back (the driver restarted at STREAMON) starts a new count:
    ``restarts`` counts those, and nothing is counted dropped.
    """

    WRAP = 1 << 32

    def __init__(self):
        self.last_raw: int | None = None
        self.value = -1
        self.dropped = 0
        self.restarts = 0

    def reset(self) -> None:
        """A new stream (STREAMON): the next sequence is taken as it comes."""
        self.last_raw = None

    def update(self, raw: int) -> int:
        raw &= self.WRAP - 1
        if self.last_raw is None:
            self.value = raw
        else:
            step = (raw - self.last_raw) % self.WRAP
            if step == 0 or step >= self.WRAP // 2:    # the same frame again, or backwards
                self.restarts += 1
                self.value = raw
            else:
                self.dropped += step - 1
                self.value += step
        self.last_raw = raw
        return self.value


class BufferClock:
    """What a camera makes of each buffer it dequeues: (capture_ns, sequence) for its Frame.

    capture_ns is buffer_capture_ns, or the time it was dequeued when the buffer carries none
    (counted in ``untimed``). sequence is the driver's, unwrapped (SequenceTracker; frames it
    skipped in ``dropped``), plus ``offset`` (a trigger's re-alignment after a reopen).
    """

    def __init__(self):
        self.sequence = SequenceTracker()
        self.untimed = 0
        self.offset = 0

    @property
    def dropped(self) -> int:
        return self.sequence.dropped

    def restart(self) -> None:
        """STREAMON again: the driver counts from 0, and no re-alignment holds."""
        self.sequence.reset()
        self.offset = 0

    def skip(self, buf: Buffer) -> None:
        """A buffer not delivered (flagged in error, or empty): its number is taken, not dropped."""
        self.sequence.update(buf.sequence)

    def stamp(self, buf: Buffer, mono_now_ns: int, real_now_ns: int) -> tuple[int, int]:
        t = buffer_capture_ns(buf, mono_now_ns, real_now_ns)
        if t is None:
            t = mono_now_ns
            self.untimed += 1
        return t, self.sequence.update(buf.sequence) + self.offset
