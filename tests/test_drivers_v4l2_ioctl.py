"""drivers.v4l2_ioctl without a camera: the struct codec against bytes the kernel's header lays
out, what a dequeued buffer means (its clock, its sequence), and a recorded stream of buffers
(the caliscope recording's real capture times, as DQBUF would hand them back) grouped into
the recording's own frame sets.

The recorded bytes come from tests/data/v4l2_structs.c, compiled against linux/videodev2.h
(Debian 12, x86-64): each struct filled in C and dumped byte for byte. Trailing zero bytes
are left off here.
"""
from __future__ import annotations

import csv
import struct

import pytest

from drivers import v4l2_ioctl as vio
from drivers.source import Frame
from drivers.sync import SoftwareSync
from drivers.sync_meter import sync_figures

MS = 1_000_000
S = 1_000_000_000

RECORDED = {   # name: (sizeof, bytes up to the last non-zero one), from tests/data/v4l2_structs.c
    "dqbuf": (88, "020000000100000055bc00000520010001000000000000003930000000000000f55b0a0000000000000000000"
                  "0000000000000000000000092100000010000000000050000000000006009"),
    "qbuf": (88, "0300000001000000000000000000000000000000000000000000000000000000000000000000000000000000"
                 "0000000000000000000000000000000001"),
    "reqbufs": (20, "040000000100000001"),
    "s_fmt": (208, "010000000000000080020000e00100004d4a504701"),
    "s_parm": (204, "010000000000000000000000010000001e"),
    "s_ctrl": (8, "02099a0064"),
}
# The offsets the C program printed: what the recorded stream below patches, byte by byte.
TS_SEC, TS_USEC, SEQUENCE = 24, 32, 56


def recorded(name: str) -> bytes:
    size, head = RECORDED[name]
    return bytes.fromhex(head).ljust(size, b"\0")


def test_ioctl_numbers_are_the_kernels():
    assert (vio.VIDIOC_QUERYCAP, vio.VIDIOC_G_FMT, vio.VIDIOC_S_FMT, vio.VIDIOC_REQBUFS,
            vio.VIDIOC_QUERYBUF, vio.VIDIOC_QBUF, vio.VIDIOC_DQBUF, vio.VIDIOC_STREAMON,
            vio.VIDIOC_STREAMOFF, vio.VIDIOC_G_PARM, vio.VIDIOC_S_PARM, vio.VIDIOC_S_CTRL) == (
        0x80685600, 0xC0D05604, 0xC0D05605, 0xC0145608, 0xC0585609, 0xC058560F, 0xC0585611,
        0x40045612, 0x40045613, 0xC0CC5615, 0xC0CC5616, 0xC008561C)
    # drivers/sysfs.py wrote these two by hand before this module: the same numbers.
    from drivers import sysfs
    assert sysfs.VIDIOC_QUERYCAP == vio.VIDIOC_QUERYCAP


def test_a_dequeued_buffer_unpacks_as_the_kernel_laid_it_out():
    buf = vio.unpack_buffer(recorded("dqbuf"))
    assert buf == vio.Buffer(index=2, type=1, bytesused=48213,
                             flags=0x1 | 0x4 | 0x2000 | 0x10000, field=1, tv_sec=12345,
                             tv_usec=678901, sequence=4242, memory=1, offset=0x50000, length=614400)
    assert buf.timestamp_ns == 12_345_678_901_000
    assert buf.clock == "monotonic" and buf.start_of_exposure and not buf.error
    assert vio.pack_buffer(buf) == recorded("dqbuf")      # and back, byte for byte
    with pytest.raises(ValueError, match="88 bytes, got 87"):
        vio.unpack_buffer(recorded("dqbuf")[:87])


def test_requests_pack_to_the_kernels_bytes():
    assert vio.queue_request(3) == recorded("qbuf")
    assert vio.pack_requestbuffers(4) == recorded("reqbufs")
    assert vio.unpack_requestbuffers(recorded("reqbufs")) == 4
    assert vio.pack_format(vio.PixFormat(640, 480, "MJPG")) == recorded("s_fmt")
    assert vio.unpack_format(recorded("s_fmt")) == vio.PixFormat(640, 480, "MJPG", field=1)
    assert vio.pack_streamparm(30) == recorded("s_parm")
    assert vio.unpack_streamparm(recorded("s_parm")) == 30.0
    assert vio.pack_control(vio.CID_EXPOSURE_ABSOLUTE, 100) == recorded("s_ctrl")
    assert vio.unpack_streamparm(vio.pack_streamparm(29.97)) == pytest.approx(29.97)
    assert vio.fourcc_code("YUYV") == 0x56595559 and vio.fourcc_text(0x47504A4D) == "MJPG"


def test_capability_reads_the_nodes_own_caps():
    raw = bytearray(vio.CAPABILITY_SIZE)
    raw[0:11] = b"uvcvideo\0\0\0"
    raw[16:31] = b"USB 2.0 Camera\0"
    struct.pack_into("<II", raw, 84, 0x84A00001 | vio.CAP_DEVICE_CAPS, 0x04200001)
    assert vio.unpack_capability(raw) == ("uvcvideo", "USB 2.0 Camera", 0x04200001)


def with_time(flags: int, t_ns: int) -> vio.Buffer:
    return vio.Buffer(0, flags=flags, tv_sec=t_ns // S, tv_usec=(t_ns % S) // 1000)


def test_buffer_time_by_its_clock_flag():
    mono, real = 500 * S, 1_700_000_000 * S
    mono_flag = vio.BUF_FLAG_TIMESTAMP_MONOTONIC
    # Monotonic: as it is, however old (a frame that waited in its queue keeps its exposure time).
    assert vio.buffer_capture_ns(with_time(mono_flag, 499_990_123_000), mono, real) == 499_990_123_000
    assert vio.buffer_capture_ns(with_time(mono_flag, 100 * S), mono, real) == 100 * S
    assert vio.buffer_capture_ns(with_time(mono_flag, 501 * S), mono, real) is None     # the future
    assert vio.buffer_capture_ns(with_time(mono_flag, 0), mono, real) is None           # none yet
    # Unknown clock: an old driver's wall-clock time is moved onto the monotonic clock.
    assert vio.buffer_capture_ns(with_time(0, real - 15 * MS), mono, real) == mono - 15 * MS
    assert vio.buffer_capture_ns(with_time(0, mono - 2 * MS), mono, real) == mono - 2 * MS
    assert vio.buffer_capture_ns(with_time(0, 100 * S), mono, real) is None             # neither
    flagged = vio.Buffer(0, flags=vio.BUF_FLAG_ERROR | vio.BUF_FLAG_TIMESTAMP_COPY)
    assert flagged.error and flagged.clock == "copy" and not flagged.start_of_exposure


def test_sequence_gaps_wrap_and_restart():
    t = vio.SequenceTracker()
    assert [t.update(s) for s in (7, 8, 10, 11, 15)] == [7, 8, 10, 11, 15]
    assert t.dropped == 1 + 3
    t = vio.SequenceTracker()
    assert [t.update(s) for s in (2**32 - 2, 2**32 - 1, 0, 2)] == [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 2]
    assert t.dropped == 1 and t.restarts == 0
    assert t.update(0) == 0 and t.restarts == 1 and t.dropped == 1    # the driver started again
    t.reset()
    assert t.update(40) == 40 and t.dropped == 1                       # STREAMON: taken as it comes


def test_buffer_clock_counts_untimed_and_keeps_a_skipped_number():
    c = vio.BufferClock()
    mono = 500 * S
    mono_flag = vio.BUF_FLAG_TIMESTAMP_MONOTONIC
    assert c.stamp(vio.Buffer(0, flags=mono_flag, tv_sec=499, sequence=0), mono, mono) == (499 * S, 0)
    c.skip(vio.Buffer(1, flags=mono_flag | vio.BUF_FLAG_ERROR, sequence=1))
    assert c.stamp(vio.Buffer(0, sequence=2), mono, mono) == (mono, 2)    # no time: dequeue time
    assert (c.untimed, c.dropped) == (1, 0)
    c.offset = 10
    assert c.stamp(vio.Buffer(0, flags=mono_flag, tv_sec=499, sequence=5), mono, mono) == (499 * S, 15)
    assert c.dropped == 2
    c.restart()
    assert c.stamp(vio.Buffer(0, flags=mono_flag, tv_sec=499, sequence=0), mono, mono) == (499 * S, 0)


def caliscope_times(caliscope_dir) -> dict[str, list[tuple[int, int]]]:
    """{camera: [(sync_index, capture_ns)]} from the recording's timestamps.csv, in capture order."""
    path = caliscope_dir / "calibration" / "extrinsic" / "timestamps.csv"
    if not path.exists():
        pytest.skip(f"{path} not present")
    out: dict[str, list[tuple[int, int]]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(f"cam_{row['cam_id']}", []).append(
                (int(row["sync_index"]), round(float(row["frame_time"]) * 1e9)))
    return {c: sorted(v, key=lambda r: r[1]) for c, v in sorted(out.items())}


def test_a_recorded_stream_of_buffers_regroups_into_the_recordings_sets(caliscope_dir):
    """The caliscope recording's real capture times as DQBUF would hand them back (the recorded
    buffer's bytes with its time and sequence patched in at the kernel's offsets), two frames of
    cam_2 lost by the driver (a gap in its sequence): unpacked, stamped and grouped by time, they
    give the recording's own frame sets, the lost views missing and counted."""
    times = caliscope_times(caliscope_dir)
    boot = 1_000 * S                    # the recording's seconds moved to a monotonic clock
    lost = {("cam_2", 10), ("cam_2", 11)}
    frames = []
    for cam, rows in times.items():
        clock = vio.BufferClock()
        for n, (index, t) in enumerate(rows):
            if (cam, n) in lost:
                continue
            raw = bytearray(recorded("dqbuf"))
            struct.pack_into("<qq", raw, TS_SEC, (boot + t) // S, ((boot + t) % S) // 1000)
            struct.pack_into("<I", raw, SEQUENCE, n)
            buf = vio.unpack_buffer(raw)
            t_ns, seq = clock.stamp(buf, boot + 60 * S, 1_700_000_000 * S)
            assert seq == n
            frames.append((Frame(cam, None, t_ns, seq), index))
        assert clock.dropped == (2 if cam == "cam_2" else 0) and clock.untimed == 0
    frames.sort(key=lambda p: p[0].capture_ns)
    index_of = {(f.camera, f.sequence): i for f, i in frames}
    cams = list(times)
    sync = SoftwareSync(cams, tolerance_ns=50 * MS)
    sets = sync.push_many([f for f, _ in frames]) + sync.flush()
    want = sorted({i for rows in times.values() for i, _ in rows})
    assert len(sets) == len(want) == 57
    for fs, index in zip(sets, want):
        assert {index_of[(f.camera, f.sequence)] for f in fs.frames if f is not None} == {index}
    assert [fs.missing for fs in sets if fs.missing] == [("cam_2",), ("cam_2",)]
    fig = sync_figures(sets, cams, 50 * MS)
    assert fig.cameras["cam_2"].dropped == 2 and fig.cameras["cam_0"].dropped == 0
    assert fig.warnings == ()
