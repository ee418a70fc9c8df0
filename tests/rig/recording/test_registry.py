"""open_recording: the reader is chosen by the file's magic bytes, never its suffix."""

from __future__ import annotations

import pytest

from rig.errors import FormatError
from rig.recording import open_recording
from tests.conftest import (
    PTP_T0,
    lvx_file,
    make_packets,
    pcapng_file,
    tele15_stream,
    udp_frame,
    write,
)
from tests.rig.recording.conftest import pcap_of


def test_reader_is_chosen_by_magic_not_suffix(tmp_path):
    stream = tele15_stream(20)
    lvx = write(tmp_path, "looks_like.pcap", lvx_file([[(0, p) for p in stream.payloads]]))
    pcap = write(tmp_path, "looks_like.lvx", pcap_of(stream.payloads))
    ng = write(
        tmp_path, "capture.pcap", pcapng_file([(PTP_T0, udp_frame(p)) for p in stream.payloads])
    )
    counts = []
    for path, fmt in ((lvx, "lvx"), (pcap, "pcap"), (ng, "pcapng")):
        with open_recording(path) as rec:
            assert rec.format == fmt
            counts.append(sum(len(b.packets) for b in rec.chunks()))
    assert counts == [len(stream.payloads)] * 3


@pytest.mark.parametrize("data", [b"", b"PK\x03\x04 not a capture", b"LASF" + bytes(100)])
def test_unknown_files_are_refused(tmp_path, data):
    path = write(tmp_path, "x.bin", data)
    with pytest.raises(
        FormatError,
        match=r"expected a pcap, pcapng or LVX file or a ROS 1 / ROS 2 / MCAP bag, got .x.bin.",
    ):
        open_recording(path)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        open_recording("/nonexistent/file.pcap")


def test_lvx_metadata(tmp_path):
    path = write(tmp_path, "a.lvx", lvx_file([[(0, make_packets(2, 1).payloads()[0])]], devices=2))
    with open_recording(path) as rec:
        assert rec.version == "1.1.0.0" and len(rec.devices) == 2
        assert rec.devices[1].broadcast_code == "SN0000000000001"
