"""summarize (the lead-inspect object): the real capture's figures, and figures that do not
depend on how the file is chunked."""

from __future__ import annotations

from rig.recording import PcapReader, Recording, open_recording, summarize
from tests.conftest import REAL_CAPTURE, requires_real_capture, tele15_stream, write
from tests.rig.recording.conftest import all_points, pcap_of


@requires_real_capture
def test_real_capture_summary():
    s = summarize(open_recording(REAL_CAPTURE))
    assert (s["point_packets"], s["imu_packets"], s["points"], s["zero_points"]) == (
        926,
        74,
        88_844,
        52,
    )
    assert s["tags"] == {"0x10": 88_580, "0x18": 264}
    assert s["data_types"] == {"2": 926, "6": 74}
    # The README's FoV: azimuth -7.28 .. +7.27 deg, elevation -8.07 .. +8.08 deg.
    assert [round(v, 2) for v in s["fov_deg"]["azimuth"]] == [-7.28, 7.27]
    assert [round(v, 2) for v in s["fov_deg"]["elevation"]] == [-8.07, 8.08]


def test_summary_extents_and_mean_do_not_depend_on_chunking(tmp_path):
    stream = tele15_stream(300, seed=3)
    path = write(tmp_path, "s.pcap", pcap_of(stream.payloads, stream.stamps_ns))
    whole = summarize(open_recording(path))
    small = summarize(Recording(path, PcapReader(path, block_size=20_000)))
    assert whole["mean_xyz"] == small["mean_xyz"]
    pts = all_points(open_recording(path))
    xyz = pts.xyz[pts.valid]
    for i, axis in enumerate("xyz"):
        assert whole["extent_m"][axis] == [float(xyz[:, i].min()), float(xyz[:, i].max())]
