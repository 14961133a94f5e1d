"""A V4L2 capture node by ioctl: only the system calls (open, ioctl, mmap, select) in the order
V4L2 wants them, with no decision of its own; the structs they pass are drivers/v4l2_ioctl.py's
pure pack / unpack functions, what a buffer means is its ``buffer_capture_ns`` and ``BufferClock``.
"""
from __future__ import annotations

import errno
import fcntl
import mmap
import os
import select
import struct

from .v4l2_ioctl import (BUF_TYPE_VIDEO_CAPTURE, Buffer, CAPABILITY_SIZE, CAP_STREAMING,
                         CAP_VIDEO_CAPTURE, PixFormat, VIDIOC_DQBUF, VIDIOC_QBUF, VIDIOC_QUERYBUF,
                         VIDIOC_QUERYCAP, VIDIOC_REQBUFS, VIDIOC_STREAMOFF, VIDIOC_STREAMON,
                         VIDIOC_S_CTRL, VIDIOC_S_FMT, VIDIOC_S_PARM, dequeue_request, pack_control,
                         pack_format, pack_requestbuffers, pack_streamparm, queue_request,
                         unpack_buffer, unpack_capability, unpack_format, unpack_requestbuffers,
                         unpack_streamparm)


class DeviceError(OSError):
    """An ioctl failed: errno, and which one in strerror (the caller names the node)."""


class Device:
    """A V4L2 capture node streaming by mmap. Only system calls, in the order V4L2 wants them:
    open -> QUERYCAP -> S_FMT -> S_PARM -> S_CTRL -> REQBUFS -> QUERYBUF + mmap -> QBUF ->
    STREAMON; then wait / DQBUF / data / QBUF per frame; STREAMOFF, munmap, close."""

    def __init__(self, node: str):
        self.node = node
        self.fd: int | None = None
        self.maps: list[mmap.mmap] = []
        self.streaming = False

    def _ioctl(self, name: str, request: int, arg):
        try:
            fcntl.ioctl(self.fd, request, arg)
        except OSError as e:
            raise DeviceError(e.errno, f"{name}: {os.strerror(e.errno or 0)}") from None
        return arg

    def open(self) -> tuple[str, str]:
        """Open the node; (driver, card). DeviceError unless it can capture by streaming."""
        if struct.calcsize("P") != 8:
            raise DeviceError(errno.ENOSYS, "the ioctl backend knows the 64-bit V4L2 layout only; "
                                            "set source.v4l2.backend = \"opencv\" on a 32-bit system")
        self.fd = os.open(self.node, os.O_RDWR | os.O_NONBLOCK)
        try:
            raw = self._ioctl("VIDIOC_QUERYCAP", VIDIOC_QUERYCAP, bytearray(CAPABILITY_SIZE))
        except DeviceError:
            self.close()
            raise
        driver, card, caps = unpack_capability(raw)
        if not caps & CAP_VIDEO_CAPTURE or not caps & CAP_STREAMING:
            self.close()
            raise DeviceError(errno.ENODEV, f"{card!r} has no streaming video capture "
                                            f"(a UVC metadata node?)")
        return driver, card

    def set_format(self, fmt: PixFormat) -> PixFormat:
        """S_FMT; the format the driver chose (it adjusts what it cannot do)."""
        return unpack_format(self._ioctl("VIDIOC_S_FMT", VIDIOC_S_FMT, pack_format(fmt)))

    def set_fps(self, fps: float) -> float:
        return unpack_streamparm(self._ioctl("VIDIOC_S_PARM", VIDIOC_S_PARM, pack_streamparm(fps)))

    def set_control(self, cid: int, value: int) -> bool:
        try:
            self._ioctl("VIDIOC_S_CTRL", VIDIOC_S_CTRL, pack_control(cid, value))
        except DeviceError:
            return False
        return True

    def start(self, buffers: int) -> int:
        """REQBUFS, map and queue every buffer, STREAMON; the number of buffers the driver gave."""
        n = unpack_requestbuffers(self._ioctl("VIDIOC_REQBUFS", VIDIOC_REQBUFS,
                                              pack_requestbuffers(buffers)))
        if n < 1:
            raise DeviceError(errno.ENOMEM, "VIDIOC_REQBUFS: no buffers given")
        for i in range(n):
            buf = unpack_buffer(self._ioctl("VIDIOC_QUERYBUF", VIDIOC_QUERYBUF, queue_request(i)))
            self.maps.append(mmap.mmap(self.fd, buf.length, mmap.MAP_SHARED,
                                       mmap.PROT_READ | mmap.PROT_WRITE, offset=buf.offset))
            self.requeue(i)
        self._ioctl("VIDIOC_STREAMON", VIDIOC_STREAMON, struct.pack("<I", BUF_TYPE_VIDEO_CAPTURE))
        self.streaming = True
        return n

    def fileno(self) -> int:
        return -1 if self.fd is None else self.fd

    def wait(self, timeout_s: float) -> bool:
        """True when a buffer is ready to dequeue within timeout_s."""
        ready, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
        return bool(ready)

    def dequeue(self) -> Buffer | None:
        """DQBUF: the next filled buffer, None when none is ready (EAGAIN)."""
        raw = dequeue_request()
        try:
            fcntl.ioctl(self.fd, VIDIOC_DQBUF, raw)
        except OSError as e:
            if e.errno == errno.EAGAIN:
                return None
            raise DeviceError(e.errno, f"VIDIOC_DQBUF: {os.strerror(e.errno or 0)}") from None
        return unpack_buffer(raw)

    def data(self, buf: Buffer) -> bytes:
        """A copy of the buffer's bytes (the mapping is the driver's again once requeued)."""
        return self.maps[buf.index][:buf.bytesused]

    def requeue(self, index: int) -> None:
        self._ioctl("VIDIOC_QBUF", VIDIOC_QBUF, queue_request(index))

    def close(self) -> None:
        if self.fd is None:
            return
        if self.streaming:
            try:
                fcntl.ioctl(self.fd, VIDIOC_STREAMOFF, struct.pack("<I", BUF_TYPE_VIDEO_CAPTURE))
            except OSError:
                pass        # unplugged: the node is gone, the kernel frees what it had
            self.streaming = False
        for m in self.maps:
            try:
                m.close()
            except (BufferError, ValueError):
                pass
        self.maps = []
        try:
            fcntl.ioctl(self.fd, VIDIOC_REQBUFS, pack_requestbuffers(0))
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None
