"""convert_recording: pcap <-> LVX bit for bit on the payloads, point exports by suffix, and
what it refuses."""

from __future__ import annotations

import os

import numpy as np
import pytest

from rig.errors import FormatError
from rig.files import OutputError
from rig.livox import decode_datagrams
from rig.recording import LvxReader, PcapReader, convert_recording
from tests import conftest as fx


def payloads_of_pcap(path, **kw) -> list[bytes]:
    return [p for c in PcapReader(path, **kw).datagram_chunks() for p in c.payloads()]


def payloads_of_lvx(path) -> list[bytes]:
    return [p.payload for p in LvxReader(path).packages()]


def test_pcap_to_lvx_to_pcap_is_bit_for_bit(tmp_path):
    stream = fx.tele15_stream(600, seed=4)
    other = fx.make_packets(2, 5, seed=5, start_ns=fx.PTP_T0 + 10_000)
    frames = [(fx.PTP_T0 + 10 * i, fx.udp_frame(p)) for i, p in enumerate(stream.payloads)]
    # A second LiDAR at another address and some foreign traffic.
    frames += [(fx.PTP_T0 + 10**6 + i, fx.udp_frame(p, src=("10.222.1.13", 60001)))
               for i, p in enumerate(other.payloads())]  # fmt: skip
    frames.insert(3, (fx.PTP_T0, fx.udp_frame(b"dns?", dst=("10.222.1.1", 53))))
    src = fx.write(tmp_path, "in.pcap", fx.pcap_file(frames))
    expected = payloads_of_pcap(src)
    result = convert_recording(src, tmp_path / "mid.lvx")
    assert result.datagrams == len(expected) == len(stream.payloads) + 5
    assert result.skipped == {"non_livox": 1}
    reader = LvxReader(tmp_path / "mid.lvx")
    assert payloads_of_lvx(tmp_path / "mid.lvx") == expected
    assert len(reader.devices) == 2
    assert [p.device_index for p in reader.packages()][-5:] == [1] * 5
    convert_recording(tmp_path / "mid.lvx", tmp_path / "out.pcap")
    assert payloads_of_pcap(tmp_path / "out.pcap") == expected
    # PTP stamps look like Unix time: they become the capture times.
    chunk = next(PcapReader(tmp_path / "out.pcap").datagram_chunks())
    batch = decode_datagrams(chunk.buf, chunk.offsets, chunk.lengths)
    np.testing.assert_array_equal(chunk.capture_ns, batch.packets["timestamp_ns"])
    ports = chunk.src_port[batch.packets["data_type"] == 6]
    assert set(ports.tolist()) == {60003}


def test_lvx_to_pcap_without_unix_stamps_uses_the_file_time(tmp_path):
    pk = fx.make_packets(2, 3, seed=6, start_ns=342_307_696_760, timestamp_type=0)
    src = fx.write(tmp_path, "a.lvx", fx.lvx_file([[(0, p) for p in pk.payloads()]]))
    os.utime(src, ns=(1_700_000_000_000_000_000, 1_700_000_000_000_000_000))
    convert_recording(src, tmp_path / "a.pcap")
    chunk = next(PcapReader(tmp_path / "a.pcap").datagram_chunks())
    expect = 1_700_000_000_000_000_000 + (pk.stamps_ns - pk.stamps_ns[0])
    np.testing.assert_array_equal(chunk.capture_ns, expect)


@fx.requires_real_capture
def test_real_capture_round_trips_through_lvx(tmp_path):
    expected = payloads_of_pcap(fx.REAL_CAPTURE)
    convert_recording(fx.REAL_CAPTURE, tmp_path / "real.lvx")
    assert payloads_of_lvx(tmp_path / "real.lvx") == expected
    convert_recording(tmp_path / "real.lvx", tmp_path / "real.pcap")
    assert payloads_of_pcap(tmp_path / "real.pcap") == expected
    again = [p for c in PcapReader(tmp_path / "real.pcap").datagram_chunks() for p in c.payloads()]
    assert len(again) == 1000


@pytest.mark.parametrize("suffix", [".ply", ".las", ".csv"])
def test_convert_exports_points(tmp_path, suffix):
    pk = fx.make_packets(2, 4, seed=7)
    src = fx.write(
        tmp_path, "a.pcap", fx.pcap_file([(fx.PTP_T0, fx.udp_frame(p)) for p in pk.payloads()])
    )
    result = convert_recording(src, tmp_path / f"a{suffix}")
    assert result.points == int(pk.valid.sum())


def test_convert_bad_input_leaves_nothing(tmp_path):
    pk = fx.make_packets(2, 3, seed=8).payloads()
    bad = bytearray(pk[1])
    bad[9] = 2
    data = fx.lvx_file([[(0, pk[0]), (0, pk[1])], [(0, pk[2][:-100])]])
    src = fx.write(tmp_path, "bad.lvx", data)
    for out in ("o.pcap", "o.lvx", "o.ply"):
        with pytest.raises(FormatError, match="LVX package needs 1363 bytes"):
            convert_recording(src, tmp_path / out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.lvx"]
    result = convert_recording(src, tmp_path / "ok.pcap", strict=False)
    assert result.datagrams == 2 and result.bad == {"package": 1}
    with pytest.raises(FormatError, match=r"expected an output ending in .pcap, .lvx, .ply"):
        convert_recording(src, tmp_path / "o.txt")


def test_convert_refuses_to_overwrite_its_input(tmp_path):
    src = fx.write(tmp_path, "in.pcap", stream_pcap())
    before = src.read_bytes()
    with pytest.raises(FormatError, match="is the input file"):
        convert_recording(src, tmp_path / "." / "in.pcap")
    assert src.read_bytes() == before


def test_output_in_a_missing_or_file_folder_is_a_typed_error(tmp_path):
    src = fx.write(tmp_path, "in.pcap", stream_pcap())
    (tmp_path / "afile").write_bytes(b"")
    for out in (tmp_path / "nodir" / "x.lvx", tmp_path / "afile" / "x.csv"):
        with pytest.raises(OutputError, match=f"cannot write {out}"):
            convert_recording(src, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "in.pcap"]


def stream_pcap() -> bytes:
    stream = fx.tele15_stream(30)
    return fx.pcap_file(
        [(int(t), fx.udp_frame(p)) for t, p in zip(stream.stamps_ns, stream.payloads)]
    )
