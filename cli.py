"""The command-line shell: the only module that prints, reads config files and sets exit codes.

Each command is a `<name>_main(argv)` function registered in `pyproject.toml`. Every failure
becomes one line on stderr (`_run`): exit 2 on bad input (`rig.errors.LeadError` and its
subclasses, a path that cannot be used), 1 when the run failed (a full disk, out of memory),
130 on Ctrl-C or SIGTERM. Heavy imports happen inside the commands so that `--help` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console
    from rich.live import Live

    from rig.errors import LeadError
    from rig.live.control import DiscoveredLidar
    from rig.live.record import RecordStatus

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports it

# OS errors that say the machine failed the run (exit 1: free space and run again), not that
# a path given was wrong (exit 2: no such file, a read-only or forbidden folder, ...).
_MACHINE_ERRNOS = frozenset(
    ("ENOSPC", "EDQUOT", "EFBIG", "EIO", "ENOMEM", "EMFILE", "ENFILE", "ENOBUFS")
)


def _run(
    body: Callable[[argparse.Namespace], int | None], parser: argparse.ArgumentParser, argv
) -> int:
    """Parse, run, and turn every failure into one line on stderr: exit 2 for bad input (the
    package's errors, a path that cannot be used), 1 when the run failed (a full disk, out of
    memory, an unexpected error), 130 on Ctrl-C or SIGTERM. Library warnings are silenced and
    tracebacks kept back unless --verbose."""
    import os
    import signal
    import warnings

    parser.add_argument(
        "--verbose",
        action="store_true",
        help="show library warnings, and the traceback of an unexpected error",
    )
    args = parser.parse_args(argv)
    # SIGTERM takes the Ctrl-C path, so writers remove their temporary files on the way out.
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    saved_env = os.environ.get("PYTHONWARNINGS")
    try:
        with warnings.catch_warnings():
            if not args.verbose:
                warnings.simplefilter("ignore")
                os.environ["PYTHONWARNINGS"] = "ignore"  # worker processes too
            return int(body(args) or 0)
    except BrokenPipeError:
        # The reader went away (`lead-inspect --json | head`): not an error worth a traceback.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:
        code, message = _failure(err)
        if args.verbose and code == EXIT_FAILED:
            import traceback

            traceback.print_exc()
        return _fail(parser, message, code)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if saved_env is None:
            os.environ.pop("PYTHONWARNINGS", None)
        else:
            os.environ["PYTHONWARNINGS"] = saved_env


def _failure(err: Exception) -> tuple[int, str]:
    """The exit code and the one-line message of a failed run."""
    import errno

    from rig.errors import LeadError

    if isinstance(err, OSError) and errno.errorcode.get(err.errno or 0) in _MACHINE_ERRNOS:
        if isinstance(err, LeadError):  # an OutputError: it names the output
            return EXIT_FAILED, str(err)
        where = f": {err.filename}" if err.filename else ""
        return EXIT_FAILED, f"{err.strerror or err}{where}"
    if isinstance(err, LeadError):
        return EXIT_BAD_INPUT, str(err)
    if isinstance(err, FileNotFoundError):
        return EXIT_BAD_INPUT, f"no such file: {err.filename}"
    if isinstance(err, IsADirectoryError):
        return EXIT_BAD_INPUT, f"expected a file, got a directory: {err.filename}"
    if isinstance(err, PermissionError):
        return EXIT_BAD_INPUT, f"permission denied: {err.filename}"
    if isinstance(err, OSError):
        where = f": {err.filename}" if err.filename else ""
        return EXIT_BAD_INPUT, f"{err.strerror or err}{where}"
    if isinstance(err, MemoryError):
        return EXIT_FAILED, f"out of memory ({str(err) or 'no detail'})"
    return EXIT_FAILED, f"unexpected {type(err).__name__}: {err} (--verbose shows the traceback)"


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


_MAX_MESSAGE = 1000  # characters: a message quoting its input must not flood the terminal


def _fail(parser: argparse.ArgumentParser, message: str, code: int = EXIT_BAD_INPUT) -> int:
    # One line whatever the message (pydantic's validation errors span several).
    text = " ".join(message.split())
    if len(text) > _MAX_MESSAGE:
        text = text[: _MAX_MESSAGE - 3] + "..."
    print(f"{parser.prog}: error: {text}", file=sys.stderr)
    return code


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error (exit 2) instead of the usage block."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    return _Parser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lead-toolkit")
    except PackageNotFoundError:
        return "unknown"


def _add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")


# --- lead-record ---------------------------------------------------------------------------------


def _record_parser() -> argparse.ArgumentParser:
    p = _parser(
        "lead-record",
        "Record a live Livox Tele-15 (SDK-1) to an LVX or pcap file.\n\n"
        "Connects (handshake, heartbeat, start sampling), optionally sets the LiDAR's UTC from a\n"
        "GNSS receiver's NMEA RMC sentences, and records until --duration, --packets, Ctrl-C or\n"
        "SIGTERM (which leave a complete file). Example:\n"
        "  lead-record drive.lvx --lidar-ip 192.168.1.12 --host-ip 192.168.1.50 --duration 60",
    )
    p.add_argument("out", help="output file, .lvx or .pcap")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--lidar-ip", type=_ipv4, help="the LiDAR's IPv4 address")
    who.add_argument("--discover", action="store_true", help="wait for the LiDAR's broadcast")
    p.add_argument(
        "--host-ip", type=_ipv4, help="this host's address on the LiDAR's network (default: found)"
    )
    p.add_argument("--data-port", type=_udp_port, default=56001, help="host data/IMU port (0: any)")
    p.add_argument("--cmd-port", type=_udp_port, default=55501, help="host command port (0: any)")
    p.add_argument("--lidar-port", type=_udp_port, default=65000, help="the LiDAR's command port")
    p.add_argument("--broadcast-port", type=_udp_port, default=55000, help="port for --discover")
    p.add_argument("--discover-timeout", type=float, default=3.0, metavar="S")
    p.add_argument(
        "--timeout", type=float, default=0.5, metavar="S", help="wait per try for an ACK (3 tries)"
    )
    p.add_argument("--broadcast-code", default="", help="LVX device code without --discover")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--packets", type=int, metavar="N", help="stop after N good packets")
    p.add_argument("--gnss", metavar="SERIAL_URL", help="NMEA serial port, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=9600, help="GNSS baud rate (8N1)")
    p.add_argument(
        "--no-control", action="store_true", help="only listen on the data port (no handshake)"
    )
    _add_version(p)
    return p


def _record(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console

    from rig.errors import RigError
    from rig.live.record import RecordOptions, check_output, record

    out = Path(args.out)
    check_output(out)
    if not args.no_control and not (args.lidar_ip or args.discover):
        raise RigError("give --lidar-ip or --discover (or --no-control to only listen)")
    if args.gnss and args.no_control:
        raise RigError("--gnss needs the control link to send set-UTC; drop --no-control")
    for name in ("duration", "packets"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            raise RigError(f"--{name} must be > 0, got {getattr(args, name)}")
    options = RecordOptions(
        lidar_ip=args.lidar_ip,
        discover=args.discover,
        host_ip=args.host_ip,
        data_port=args.data_port,
        cmd_port=args.cmd_port,
        lidar_port=args.lidar_port,
        broadcast_port=args.broadcast_port,
        discover_timeout_s=args.discover_timeout,
        timeout_s=args.timeout,
        broadcast_code=args.broadcast_code,
        duration_s=args.duration,
        max_packets=args.packets,
        gnss_url=args.gnss,
        gnss_baud=args.baud,
        control=not args.no_control,
    )
    result = record(out, options, _RecordDisplay(Console(stderr=True)))
    interrupted = " - interrupted" if result.interrupted else ""
    print(f"recorded {out} ({result.packets} packets){interrupted}")
    print(_record_status(result.status, final=True))
    return 0


class _RecordDisplay:
    """lead-record's `rig.live.record.RecordMonitor`: the LiDAR found and warnings on stderr, the
    counts in a rich live line while recording."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self._live: Live | None = None

    def found(self, lidar: DiscoveredLidar) -> None:
        code = lidar.info.broadcast_code or "(no code)"
        self.console.print(f"found LiDAR {code} at {lidar.ip}:{lidar.port}")

    def recording(self) -> Live:
        """The live line, shown while the receiving loop runs (a transient rich Live)."""
        from rich.live import Live

        self._live = Live(console=self.console, refresh_per_second=4, transient=True)
        return self._live

    def status(self, status: RecordStatus) -> None:
        if self._live is not None:
            self._live.update(_record_status(status))

    def warning(self, message: str) -> None:
        self.console.print(f"lead-record: warning: {message}")


def _record_status(status: RecordStatus, *, final: bool = False) -> str:
    stats = status.stats
    rate = stats.points / stats.elapsed_s if stats.elapsed_s > 0 else 0.0
    parts = [
        f"packets {stats.packets}",
        f"bytes {stats.bytes}",
        f"points/s {rate:,.0f}",
        f"bad {stats.bad_count}" + (f" {stats.bad}" if stats.bad and final else ""),
        f"gaps {stats.gaps} ({stats.missing} missing)",
        f"time jumps {stats.time_jumps}",
        f"duration {stats.elapsed_s:.1f} s",
    ]
    if status.heartbeats_missed:
        parts.append(f"heartbeats missed {status.heartbeats_missed}")
    gnss = status.gnss
    if gnss is not None:
        parts.append(f"set-UTC {gnss.synced} (RMC {gnss.rmc}, void {gnss.void}, bad {gnss.bad})")
    return "  ".join(parts)


def record_main(argv: Sequence[str] | None = None) -> int:
    """lead-record: record a live Livox sensor to LVX or pcap."""
    return _run(_record, _record_parser(), argv)


# --- lead-inspect / lead-convert (recorded Livox files) ------------------------------------------


def _udp_port(text: str) -> int:
    """argparse type: a UDP port number 0 to 65535."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 0xFFFF:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0 to 65535, got {text!r}")
    return port


def _ipv4(text: str) -> str:
    """argparse type: a dotted IPv4 address."""
    import ipaddress

    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IPv4 address, got {text!r}") from None


def _recording_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--topic",
        metavar="TOPIC",
        help="bags only: the Livox point topic, CustomMsg or PointCloud2 (default /livox/lidar)",
    )
    parser.add_argument(
        "--imu-topic",
        metavar="TOPIC",
        help="bags only: the sensor_msgs/Imu topic (default /livox/imu where the bag has it)",
    )
    parser.add_argument(
        "--port",
        type=_udp_port,
        default=None,
        metavar="N",
        help="pcap only: UDP destination port of the Livox data (the SDK's data port is 56001); "
        "default: every UDP datagram that looks like a Livox packet",
    )
    parser.add_argument(
        "--lenient",
        action="store_true",
        help="skip and count malformed records and packets instead of stopping at the first",
    )


class _LazyVersion(argparse.Action):
    """--version that looks the version up only when asked: importlib.metadata is a measurable
    share of lead-inspect's start-up."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kwargs) -> None:
        kwargs.setdefault("help", "show the version and exit")
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"{parser.prog} {_version()}")
        parser.exit()


def inspect_main(argv: Sequence[str] | None = None) -> int:
    """lead-inspect: summarise a pcap, pcapng or LVX recording of a Livox sensor, or a bag."""
    parser = _parser(
        "lead-inspect",
        "Summarise a recorded Livox file (pcap, pcapng, LVX 1.0/1.1): packets by data type, real\n"
        "and no-return points, tags, stamps and packet spacing, field of view, status word, bad\n"
        "and skipped traffic. A bag (ROS 1 .bag, ROS 2 folder, .mcap): its topics with type,\n"
        "count, rate and time span, and the same summary of its Livox topic.",
    )
    parser.add_argument("--version", action=_LazyVersion)
    parser.add_argument("path", help="the recording (.pcap, .pcapng, .lvx, .bag, .mcap, a folder)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    _recording_args(parser)

    def body(args: argparse.Namespace) -> int:
        from rig.recording import open_recording, summarize

        with open_recording(args.path, **_open_args(args)) as rec:
            summary = summarize(rec)
        if args.json:
            _print_json(summary)
        else:
            _print_inspect_table(summary)
        return 0

    return _run(body, parser, argv)


def _print_inspect_table(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    def fmt(v) -> str:
        if isinstance(v, float):
            return f"{v:,.6g}"
        if isinstance(v, list):  # [min, max] extents; 3-vectors in parentheses
            if len(v) == 2:
                return " .. ".join(fmt(x) for x in v)
            return "(" + ", ".join(fmt(x) for x in v) + ")"
        if isinstance(v, dict):
            return ", ".join(f"{k}: {fmt(x)}" for k, x in v.items()) or "-"
        return "-" if v is None else f"{v:,}" if isinstance(v, int) else str(v)

    table = Table(title=f"{s['path']} ({s['format']} {s['version']})", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    rows = [
        ("packets", f"{s['packets']:,} ({s['point_packets']:,} point, {s['imu_packets']:,} IMU)"),
        ("data types", fmt(s["data_types"])),
        ("timestamp type", fmt(s["timestamp_types"])),
        ("points", f"{s['points']:,} real returns, {s['zero_points']:,} no-return slots"),
        ("tags", fmt(s["tags"])),
        ("first / last stamp ns", f"{fmt(s['first_stamp_ns'])} / {fmt(s['last_stamp_ns'])}"),
        ("duration s", fmt(s["duration_s"])),
        ("point rate Hz", fmt(s["point_rate_hz"])),
        ("packet spacing ns", fmt(s["packet_spacing_ns"])),
        ("time jumps back", fmt(s["time_jumps_back"])),
        ("mean xyz m", fmt(s["mean_xyz"])),
        ("range m", fmt(s["range_m"])),
        ("extent m", fmt(s["extent_m"])),
        ("fov deg", fmt(s["fov_deg"])),
        ("status", fmt(s["status"])),
        ("first IMU", fmt(s["imu_first"])),
        ("bad packets", fmt(s["bad_packets"])),
        ("skipped", fmt(s["skipped"])),
    ]
    for device in s["devices"]:
        rows.append((f"device {device['device_index']}", fmt(device)))
    if "topics" in s:
        rows.insert(0, ("Livox topic", f"{s['lidar_topic']['topic']} ({s['lidar_topic']['type']})"))
        rows.insert(1, ("IMU topic", fmt(s["imu_topic"])))
        rows.insert(2, ("point times", fmt(s["point_times"])))
    for name, value in rows:
        table.add_row(name, value)
    console = Console()
    console.print(table)
    if "topics" in s:
        topics = Table(title="topics")
        for col in ("topic", "type", "messages", "rate Hz", "span s"):
            topics.add_column(col, justify="left" if col in ("topic", "type") else "right")
        for t in s["topics"]:
            topics.add_row(t["topic"], t["type"], f"{t['count']:,}", fmt(t["rate_hz"]),
                           fmt(t["span_s"]))  # fmt: skip
        console.print(topics)


def _open_args(args: argparse.Namespace) -> dict:
    """open_recording's keywords from the recording options (`_recording_args`)."""
    out: dict = {"port": args.port, "strict": not args.lenient, "topic": args.topic}
    if args.imu_topic is not None:
        out.update(imu_topic=args.imu_topic, imu_required=True)
    return out


def convert_main(argv: Sequence[str] | None = None) -> int:
    """lead-convert: pcap/pcapng <-> LVX v1.1, any recording to a bag, export of points."""
    parser = _parser(
        "lead-convert",
        "Convert a Livox recording by OUT's suffix: .pcap (libpcap, ns) or .lvx (LVX 1.1) copy the\n"
        "datagrams bit for bit and in order; .bag (ROS 1), .mcap, or a name without a suffix (a\n"
        "ROS 2 bag folder) write the stream as livox_ros_driver records it (CustomMsg or\n"
        "PointCloud2 frames, sensor_msgs/Imu), optionally with camera frames and an NMEA log;\n"
        ".ply, .las (1.4, format 6) and .csv export the real returns (LiDAR frame, metres).\n"
        "IN may be a bag too. Example:\n"
        "  lead-convert CAPTURE/lidar/tele15.pcap drive.bag --frames CAPTURE/camera",
    )
    parser.add_argument("--version", action=_LazyVersion)
    parser.add_argument("input", metavar="IN", help="a .pcap, .pcapng, .lvx recording or a bag")
    parser.add_argument(
        "output",
        metavar="OUT",
        help="the output: .pcap, .lvx, .bag, .mcap, FOLDER, .ply, .las, .csv",
    )
    _recording_args(parser)
    bag = parser.add_argument_group("bag outputs")
    bag.add_argument("--as", dest="points_as", choices=["custommsg", "pointcloud2"],
                     default="custommsg", help="point message type (default custommsg)")  # fmt: skip
    bag.add_argument("--frame-ms", type=float, default=100.0, metavar="MS",
                     help="point message length (default 100, the driver's 10 Hz)")  # fmt: skip
    bag.add_argument("--storage", choices=["sqlite3", "mcap"], default="sqlite3",
                     help="a ROS 2 folder's storage (default sqlite3)")  # fmt: skip
    bag.add_argument(
        "--frames", metavar="DIR", help="add a camera frames folder as sensor_msgs/Image"
    )
    bag.add_argument("--bayer", choices=["RG", "BG", "GR", "GB"],
                     help="the frames are mosaics of this pattern (bayer_xxxx encodings)")  # fmt: skip
    bag.add_argument("--nmea", metavar="LOG", help="add an NMEA log as nmea_msgs/Sentence")
    bag.add_argument("--out-topics", nargs=4, metavar=("LIDAR", "IMU", "CAMERA", "GNSS"),
                     help="the topics written (default /livox/lidar /livox/imu /camera/image "
                          "/nmea_sentence)")  # fmt: skip

    def body(args: argparse.Namespace) -> int:
        from pathlib import Path

        from rig.recording import convert_recording
        from rig.ros.conversion import BagOptions

        topics = dict(zip(("lidar_topic", "imu_topic", "camera_topic", "gnss_topic"),
                          args.out_topics or ()))  # fmt: skip
        options = BagOptions(
            points_as=args.points_as, frame_ms=args.frame_ms, storage=args.storage,
            frames=Path(args.frames) if args.frames else None, bayer=args.bayer,
            nmea=Path(args.nmea) if args.nmea else None, **topics,
        )  # fmt: skip
        progress, done = _convert_progress()
        try:
            result = convert_recording(
                args.input, args.output, progress=progress, bag=options, **_open_args(args)
            )
        finally:
            done()
        what = f"{result.points:,} points" if result.points else f"{result.datagrams:,} datagrams"
        if result.messages:
            what = ", ".join(f"{n:,} {t}" for t, n in result.messages.items()) + " messages"
        extra = ""
        if result.bad:
            extra += f", bad {result.bad}"
        if result.skipped:
            extra += f", skipped {result.skipped}"
        print(f"{parser.prog}: wrote {what} to {result.output}{extra}", file=sys.stderr)
        return 0

    return _run(body, parser, argv)


def _convert_progress():
    """A rich counter on stderr when it is a terminal; otherwise nothing."""
    if not sys.stderr.isatty():
        return None, lambda: None
    from rich.progress import Progress, SpinnerColumn, TextColumn

    bar = Progress(SpinnerColumn(), TextColumn("{task.description} {task.completed:,.0f}"))
    task = bar.add_task("converting")
    bar.start()
    return (lambda n: bar.update(task, completed=n)), bar.stop


# --- lead-intrinsics (camera calibration from ChArUco views) -------------------------------------


def intrinsics_main(argv: Sequence[str] | None = None) -> int:
    """lead-intrinsics: calibrate a camera's K and distortion from a folder of ChArUco views."""
    parser = _parser(
        "lead-intrinsics",
        "Calibrate pinhole + distortion intrinsics (OpenCV model) from the ChArUco board views in\n"
        "a frames folder (images + timestamps.csv), and report the reprojection error. With\n"
        "--print-board, write a printable board image instead.",
    )
    _add_version(parser)
    parser.add_argument("frames", nargs="?", help="frames folder holding timestamps.csv")
    parser.add_argument(
        "--board",
        nargs=4,
        required=True,
        metavar=("COLS", "ROWS", "SQUARE_M", "MARKER_M"),
        help="squares across and down, square and marker side in metres",
    )
    parser.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary name")
    parser.add_argument(
        "--legacy", action="store_true", help="board printed with the pre-4.6 OpenCV layout"
    )
    parser.add_argument("--bayer", choices=["RG", "BG", "GR", "GB"], help="demosaic frames")
    parser.add_argument(
        "--raw-shape", nargs=3, type=int, metavar=("W", "H", "BITS"), help="layout of .raw frames"
    )
    parser.add_argument("--every", type=int, default=1, metavar="N", help="use every N-th frame")
    parser.add_argument(
        "--n-dist", type=int, choices=[4, 5, 8], default=5, help="distortion coefficients"
    )
    parser.add_argument("--min-corners", type=int, default=8, help="corners a view needs")
    parser.add_argument(
        "--max-view-error", type=float, metavar="PX", help="drop views above this RMS and refit"
    )
    parser.add_argument("--out", metavar="YAML", help="write intrinsics + calibration report")
    parser.add_argument("--print-board", metavar="PNG", help="write the board image and exit")
    parser.add_argument("--px-per-square", type=int, default=100, help="for --print-board")

    def body(args: argparse.Namespace) -> int:
        from rig.charuco import CharucoBoardSpec, board_image, calibrate_intrinsics
        from rig.errors import CameraError

        cols, rows, square, marker = args.board
        try:
            size = (int(cols), int(rows), float(square), float(marker))
        except ValueError as err:
            raise CameraError(f"--board: expected COLS ROWS SQUARE_M MARKER_M, got {err}") from err
        spec = CharucoBoardSpec(*size, dictionary=args.dictionary, legacy=args.legacy)
        if args.print_board:
            if not args.print_board.lower().endswith(".png"):
                raise CameraError(f"--print-board writes a PNG, got {args.print_board!r}")
            _intrinsics_write_png(args.print_board, board_image(spec, args.px_per_square))
            print(f"{parser.prog}: wrote the board to {args.print_board}", file=sys.stderr)
            return 0
        if not args.frames:
            parser.error("give a frames folder (or --print-board)")
        if args.every < 1:
            parser.error("--every must be >= 1")
        report = _intrinsics_calibrate(args, spec, calibrate_intrinsics)
        if args.out:
            _intrinsics_write_yaml(args.out, report)
        _print_json(report)
        return 0

    return _run(body, parser, argv)


def _intrinsics_calibrate(args, spec, calibrate_intrinsics):
    from rig.frames import FrameFolder

    frames = FrameFolder(args.frames, bayer=args.bayer, raw_shape=args.raw_shape)
    picked = range(0, len(frames), args.every)
    advance, done = _convert_progress()

    def images():
        for n, i in enumerate(picked, start=1):
            yield frames.load(i)
            if advance is not None:
                advance(n)

    try:
        result = calibrate_intrinsics(
            spec,
            images(),
            min_corners=args.min_corners,
            n_dist=args.n_dist,
            max_view_error_px=args.max_view_error,
        )
    finally:
        done()
    index = list(picked)
    report = {
        "intrinsics": result.intrinsics.to_dict(),
        "rms_px": result.rms_px,
        "fov_deg": list(result.intrinsics.fov_deg),
        "board": spec.to_dict(),
        "frames": str(args.frames),
        "views_used": [index[i] for i in result.views_used],
        "per_view_rms_px": [float(e) for e in result.per_view_errors_px],
        "views_rejected": {
            str(index[i]): reason
            for i, reason in zip(result.views_rejected, result.rejection_reasons)
        },
    }
    return report


def _intrinsics_write_yaml(path: str, report: dict) -> None:
    import yaml

    from rig.files import OutputFile

    with OutputFile(path) as out:
        out.file.write(yaml.safe_dump(report, sort_keys=False).encode())


def _intrinsics_write_png(path: str, image) -> None:
    import cv2

    from rig.camera import CameraError
    from rig.files import OutputFile

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise CameraError("could not encode the board image as PNG")
    with OutputFile(path) as out:
        out.file.write(buf.tobytes())


# --- lead-simulate (the rig simulator) -----------------------------------------------------------


def simulate_main(argv: Sequence[str] | None = None) -> int:
    """lead-simulate: simulate a Tele-15 + camera + VZ-2000 capture of a procedural street."""
    parser = _parser(
        "lead-simulate",
        "Simulate a capture of a procedural street (different per seed) by a Livox Tele-15, a\n"
        "camera and a Riegl VZ-2000, in the capture layout the tools read (see\n"
        "docs/capture-layout.md): OUT/rig.yaml, lidar/, camera/, tls/, gnss/, and the ground\n"
        "truth in OUT/truth/. Same seed, same bytes. The run writes into a temporary folder\n"
        "beside OUT and renames it at the end.",
    )
    parser.add_argument("--version", action=_LazyVersion)
    parser.add_argument("out", metavar="OUT", help="the capture folder to create")
    parser.add_argument(
        "--preset",
        choices=("tiny", "demo", "full"),
        default="demo",
        help="size: tiny (tests, seconds), demo (README demo), full (1536x1024, dense scans)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="the street (default 0)")
    parser.add_argument(
        "--formats",
        default="pcap,lvx",
        metavar="LIST",
        help="LiDAR containers, comma separated, from pcap,lvx; the first is the one rig.yaml "
        "names (default pcap,lvx)",
    )
    parser.add_argument(
        "--bayer",
        choices=("RG", "BG", "GR", "GB"),
        default=None,
        help="write camera frames as single-channel Bayer mosaics of this pattern (PNG)",
    )
    parser.add_argument(
        "--time-sync",
        choices=("ptp", "gps"),
        default="ptp",
        help="LiDAR time stamps: ptp (type 1, default) or gps (type 3, PPS + GPRMC)",
    )
    parser.add_argument("--force", action="store_true", help="replace OUT if it is not empty")

    def body(args: argparse.Namespace) -> int:
        from rig.errors import RigError
        from rig.sim import simulate

        formats = [f.strip() for f in args.formats.split(",") if f.strip()]
        if args.seed < 0:
            raise RigError(f"--seed must be a non-negative integer, got {args.seed}")
        # `_run` turns SIGTERM into KeyboardInterrupt: the temporary folder goes, OUT is untouched
        progress, done = _simulate_progress()
        try:
            result = simulate(
                args.out,
                args.preset,
                args.seed,
                formats=formats,
                bayer=args.bayer,
                time_sync=args.time_sync,
                force=args.force,
                progress=progress,
            )
        finally:
            done()
        _print_simulate_summary(result)
        return 0

    return _run(body, parser, argv)


_SIM_STAGES = {
    "scene": "street and drive",
    "lidar": "Tele-15 packets",
    "camera": "camera frames",
    "tls": "VZ-2000 scans",
    "gnss": "GNSS log",
    "truth": "truth and rig.yaml",
}


def _simulate_progress() -> tuple[Callable[[str, int, int], None] | None, Callable[[], None]]:
    """One rich progress bar per stage on stderr when it is a terminal; otherwise nothing."""
    if not sys.stderr.isatty():
        return None, lambda: None
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TaskID,
        TextColumn,
        TimeElapsedColumn,
    )

    bar = Progress(
        TextColumn("{task.description:<20}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
    )
    tasks: dict[str, TaskID] = {}

    def update(stage: str, done: int, total: int) -> None:
        if stage not in tasks:
            tasks[stage] = bar.add_task(_SIM_STAGES.get(stage, stage), total=max(total, 1))
        bar.update(tasks[stage], completed=done, total=max(total, 1))

    bar.start()
    return update, bar.stop


def _print_simulate_summary(result) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"lead-simulate: {result.preset} preset, seed {result.seed} -> {result.out_dir}"
    )
    table.add_column("stage")
    table.add_column("items", justify="right")
    table.add_column("seconds", justify="right")
    table.add_column("rate", justify="right")
    for s in result.stages:
        rate = f"{s.rate:,.1f} {s.unit}/s" if s.name in ("lidar", "camera", "tls") else ""
        table.add_row(
            _SIM_STAGES.get(s.name, s.name), f"{s.items:,} {s.unit}", f"{s.seconds:.2f}", rate
        )
    table.add_row("total", "", f"{sum(s.seconds for s in result.stages):.2f}", "")
    Console().print(table)
    c = result.counts
    print(
        f"LiDAR {c['lidar_packets']:,} point packets ({c['lidar_returns']:,} returns), "
        f"{c['imu_packets']:,} IMU; camera {c['camera_frames']:,} frames "
        f"({c['station_frames']:,} at stations); TLS {c['tls_points']:,} points"
    )


# --- lead-train / lead-eval (model/) ---------------------------------------------------------


def _load_config_file(path, error: type[LeadError] | None = None) -> dict:
    """A YAML (or JSON) file of settings as a mapping ({} when empty); `error` (default
    ModelError) is raised with a one-line message when it is not valid YAML or not a mapping."""
    from model.errors import ModelError
    from rig.settings import read_mapping

    return read_mapping(path, ModelError if error is None else error)


def train_main(argv: Sequence[str] | None = None) -> int:
    """lead-train DS --out RUN [--config FILE] [--preset tiny|cpu|paper] [--resume]
    [--from-teacher CHECKPOINT] [--dump-config]"""
    parser = _parser(
        "lead-train",
        "Train the LEAD extender on a dataset folder: the self-supervised teacher (STN), then\n"
        "the propagative generator (PPG) with its discriminators. Checkpoints, the resolved\n"
        "config, losses.jsonl and TensorBoard logs go into RUN; RUN/model.pt is the result.\n"
        "Several GPUs: torchrun --nproc_per_node N $(which lead-train) DS --out RUN ...",
    )
    parser.add_argument("dataset", nargs="?", help="dataset folder (lead-build-dataset output)")
    parser.add_argument("--out", help="run folder (checkpoints, logs, model.pt)")
    parser.add_argument("--config", help="YAML file of config overrides (applied over the preset)")
    parser.add_argument(
        "--preset",
        choices=["tiny", "cpu", "paper"],
        help="named settings (default: the paper's defaults)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue RUN from its latest checkpoint"
    )
    parser.add_argument(
        "--from-teacher",
        metavar="CHECKPOINT",
        help="skip the teacher phase: take the teacher and pose network of an earlier run's "
        "model.pt (only generator-phase settings may differ from that run's)",
    )
    parser.add_argument(
        "--dump-config", action="store_true", help="print the resolved config as YAML and exit"
    )
    _add_version(parser)
    return _run(_train, parser, argv)


def _train(args: argparse.Namespace) -> int:
    from pathlib import Path

    import yaml

    from model.config import train_config
    from model.errors import ModelError

    overrides = _load_config_file(args.config) if args.config else None
    run_cfg = Path(args.out) / "config.json" if args.out else None
    if (
        args.resume
        and args.config is None
        and args.preset is None
        and run_cfg is not None
        and run_cfg.exists()
    ):
        from model.checkpoints import read_run_json, stored_config

        cfg = stored_config(read_run_json(run_cfg), str(run_cfg))  # the run's own config
    else:
        cfg = train_config(args.preset, overrides)
    if args.dump_config:
        print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="")
        return 0
    if not args.dataset or not args.out:
        raise ModelError("lead-train needs a dataset folder and --out RUN (or --dump-config)")
    from model.data import open_split
    from model.train import train

    source = open_split(args.dataset, cfg.data.split)
    w_travel = cfg.extensions.loss.w_travel
    if w_travel > 0 and not any(r.travel_m for r in source.records):
        print(
            f"lead-train: note: extensions.loss.w_travel is {w_travel:g} but no {cfg.data.split} "
            "sample records travel_m (no GNSS log in the captures?): the term adds nothing",
            file=sys.stderr,
        )
    update, stop = _train_progress(cfg.optim.teacher_steps + cfg.optim.generator_steps)
    try:
        path = train(
            cfg,
            source,
            args.out,
            resume=args.resume,
            callback=update,
            teacher_from=args.from_teacher,
        )
    finally:
        stop()
    print(f"lead-train: {path}")
    return 0


def _train_progress(total: int):
    """A rich bar with the phase and the latest losses on a terminal; returns (callback, stop)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("{task.fields[phase]:>9}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[losses]}"),
        console=console,
        disable=not console.is_terminal,  # a log file gets the result, not the bar's frames
    )
    task = bar.add_task("train", total=total, phase="", losses="")
    started = False

    def update(p) -> None:
        nonlocal started
        if not started:  # drawn from the first step on, so set-up errors print on a clean line
            bar.start()
            started = True
        losses = " ".join(f"{k} {v:.4g}" for k, v in p.losses.items())
        bar.update(task, completed=p.step, phase=p.phase, losses=losses)

    def stop() -> None:
        if started:
            bar.stop()

    return update, stop


def eval_main(argv: Sequence[str] | None = None) -> int:
    """lead-eval CHECKPOINT DS [--json] [--out DIR] [--config FILE]"""
    parser = _parser(
        "lead-eval",
        "Evaluate a trained LEAD model on a dataset split: the paper's metrics (AbsRel, SqRel,\n"
        "RMSE, RMSE log, delta < 1.25^k) per region (all valid GT; outside the partial-depth\n"
        "input) and range (<80 m, >80 m, all), the ablation rows STN / STN+PPG / STN+PPG+PDC\n"
        "(the paper's compositions; with extensions.model.keep_measured also the rows '+keep',\n"
        "what predict returns), the IP-Basic and MonoDepth2-P baselines, the uncertainty's AUSE,\n"
        "errors by distance from the input, and paired per-image differences between rows with\n"
        "95 % intervals over stations.",
    )
    parser.add_argument("checkpoint", help="RUN/model.pt (or a training checkpoint)")
    parser.add_argument("dataset", help="dataset folder")
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the table as JSON {method: {region: {range: {metric: value}}}}",
    )
    parser.add_argument(
        "--out",
        help="write results.md, results.json, sparsification.json, comparisons.json, "
        "by_distance.json and panels/ here",
    )
    parser.add_argument(
        "--config", help="YAML file of evaluation settings (split, depth clamp, panels, ...)"
    )
    parser.add_argument(
        "--max-gt-depth",
        type=float,
        metavar="M",
        help="score ground truth nearer than M metres only (default 500, the Tele-15's rated "
        "range; 0: score all of it); overrides the config file",
    )
    _add_version(parser)
    return _run(_eval, parser, argv)


def _eval(args: argparse.Namespace) -> int:
    import contextlib
    from pathlib import Path

    from model.config import eval_config
    from model.data import open_split
    from model.evaluate import evaluate, table_json, to_markdown, write_outputs
    from model.inference import load_checkpoint
    from rig.files import NewEntries

    overrides = dict(_load_config_file(args.config)) if args.config else {}
    if args.max_gt_depth is not None:
        overrides["max_gt_depth"] = args.max_gt_depth  # 0: no cap (EvalConfig)
    cfg = eval_config(overrides)
    model = load_checkpoint(args.checkpoint, device=cfg.device)
    source = open_split(args.dataset, cfg.split)
    out = Path(args.out) if args.out else None
    update, stop = _eval_progress()
    # A refused evaluation (a bad sample half way) leaves --out as it found it.
    with NewEntries(out) if out else contextlib.nullcontext():
        try:
            result = evaluate(model, source, cfg, out, progress=update)
        finally:
            stop()
        if out:
            write_outputs(result, out)
    if args.json:
        _print_json(table_json(result))
    else:
        print(to_markdown(result), end="")
    return 0


def _eval_progress():
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("evaluating"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=not console.is_terminal,  # a log file gets the table, not the bar's frames
    )
    task = bar.add_task("eval", total=None)
    bar.start()

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return update, bar.stop


# --- lead-build-dataset (dataset/) -------------------------------------------------------------


def build_dataset_main(argv: Sequence[str] | None = None) -> int:
    """lead-build-dataset CAPTURE... --out DS [--kitti ROOT] [--workers N] [--executor local|ray]
    [--config FILE] [--dump-config]"""
    parser = _parser(
        "lead-build-dataset",
        "Build (or resume) a dataset folder (docs/dataset-format.md): every camera frame of the\n"
        "captures' drives becomes a train sample (image, partial depth from the Tele-15,\n"
        "neighbours t-1/t+1); the frames of the TLS stations that calibration.yaml accepted\n"
        "become test samples with ground truth rendered from the aligned scan. --kitti ROOT\n"
        "adds KITTI raw drives, resampled into MEMS-like partial depth. A rerun skips finished\n"
        "samples; an interrupted build leaves no partial sample. Exit status: 0 when every\n"
        "sample was built, 1 when some failed (listed), 2 on bad input.",
    )
    parser.add_argument("captures", nargs="*", metavar="CAPTURE", help="capture folders (rig.yaml)")
    parser.add_argument("--out", help="dataset folder to create or resume")
    parser.add_argument("--kitti", metavar="ROOT", help="KITTI raw-data root (<date>/<drive>/...)")
    parser.add_argument("--workers", type=int, help="parallel workers (default: config, 1)")
    parser.add_argument("--executor", choices=["local", "ray"], help="process pool or Ray")
    parser.add_argument("--config", help="YAML file of build settings (see --dump-config)")
    parser.add_argument(
        "--dump-config", action="store_true", help="print the resolved config as YAML and exit"
    )
    _add_version(parser)
    return _run(_build_dataset, parser, argv)


def _build_dataset_config(args: argparse.Namespace):
    from dataset.build import BuildConfig, BuildError
    from rig.settings import validate

    data = _load_config_file(args.config, BuildError) if args.config else {}
    for key in ("workers", "executor"):
        if getattr(args, key) is not None:
            data[key] = getattr(args, key)
    return validate(BuildConfig, data, args.config or "options", BuildError)


def _build_dataset(args: argparse.Namespace) -> int:
    import yaml

    from dataset.build import BuildError, build_dataset
    from rig.files import atomic_write

    cfg = _build_dataset_config(args)
    if args.dump_config:
        print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="")
        return 0
    if not args.out:
        raise BuildError("--out DS is required")
    if not args.captures and not args.kitti:
        raise BuildError("give capture folders and/or --kitti ROOT")
    update, stop = _build_progress()
    try:
        summary = build_dataset(
            args.out, captures=args.captures, kitti=args.kitti, cfg=cfg, progress=update
        )
    finally:
        stop()
    from pathlib import Path

    text = yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
    atomic_write(Path(args.out) / "build-config.yaml", text.encode())
    _build_summary(summary)
    return 1 if summary.failed else 0


def _build_progress():
    """A rich bar on stderr (samples built, failures) when it is a terminal; else nothing."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    if not console.is_terminal:
        return (lambda *a: None), (lambda: None)
    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[failed]} failed"),
        TimeElapsedColumn(),
        console=console,
    )
    task = bar.add_task("building", total=None, failed=0)
    state = {"failed": 0}
    bar.start()

    def update(stage: str, done: int, total: int, result) -> None:
        if result is not None and result.error is not None:
            state["failed"] += 1
        desc = "building" if stage == "build" else "manifest, splits, card"
        bar.update(task, description=desc, completed=done, total=total, failed=state["failed"])

    return update, bar.stop


def _build_summary(summary) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"dataset {summary.out}")
    columns = ("planned", "built", "skipped (done)", "failed", "train", "val", "test", "samples/s")
    for col in columns:
        table.add_column(col, justify="right")
    s = summary.splits
    table.add_row(
        str(summary.planned), str(summary.built), str(summary.skipped), str(summary.failed),
        str(s.get("train", 0)), str(s.get("val", 0)), str(s.get("test", 0)),
        f"{summary.samples_per_s:.2f}",
    )  # fmt: skip
    console.print(table)
    for note in summary.notes:
        console.print(f"note: {note}", soft_wrap=True, markup=False)
    for sid, err in summary.failures[:20]:
        console.print(f"failed: {sid}: {err}", soft_wrap=True, markup=False)
    if len(summary.failures) > 20:
        console.print(f"... and {len(summary.failures) - 20} more failures")
    # Paths are printed unwrapped so they can be copied (and grepped) whole.
    console.print(f"card: {summary.out / 'card.md'}", soft_wrap=True, markup=False)


# --- lead-calibrate ------------------------------------------------------------------------------


def calibrate_main(argv: Sequence[str] | None = None) -> int:
    """lead-calibrate CAPTURE [--json] [--config FILE] [--dump-config] [--station NAME ...]
    [--[no-]refine-extrinsic]"""
    parser = _parser(
        "lead-calibrate",
        "Align every TLS station of a capture: the Tele-15 points of the station's window\n"
        "(accumulated; deskewed with KISS-ICP odometry where the vehicle moved) are registered\n"
        "to its scan by coarse-to-fine point-to-plane ICP from rig.yaml's guess (global FPFH +\n"
        "RANSAC registration where that fails), then judged against what the scan shows: the\n"
        "aligned points must lie where the scanner's rays stopped (consistency), the residual\n"
        "must be what both sensors' noise makes it, and the point-to-plane system must be well\n"
        "conditioned. Writes CAPTURE/calibration.yaml (a\n"
        "rejected station gets its verdict, never a transform) and CAPTURE/qa/*.png (the scan\n"
        "over a camera frame, residual histograms). Exit status: 0 when every station is\n"
        "accepted, 1 when one is rejected, 2 on bad input (nothing written).",
    )
    parser.add_argument("capture", nargs="?", metavar="CAPTURE", help="capture folder (rig.yaml)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON only")
    parser.add_argument("--config", help="YAML file of settings (see --dump-config)")
    parser.add_argument(
        "--dump-config", action="store_true", help="print the resolved config as YAML and exit"
    )
    parser.add_argument(
        "--station", action="append", metavar="NAME", help="calibrate only this station (repeat)"
    )
    parser.add_argument(
        "--mcap",
        metavar="OUT",
        help="also write the calibration as a Foxglove MCAP: per station the accumulated sweep, "
        "the aligned scan, the camera frame with the scan projected, the TF tree",
    )
    parser.add_argument(
        "--refine-extrinsic",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="refine T_cam_lidar from the accepted stations' frames (mutual information of "
        "the scan's reflectance and the image; edge alignment for scans without reflectance); "
        "applied only when it raises the score enough (default: the config's "
        "refine_extrinsic, on)",
    )
    _add_version(parser)
    return _run(_calibrate, parser, argv)


def _calibrate_config(path):
    from dataset.calibration import config_from_dict
    from dataset.errors import CalibrationFileError

    if path is None:
        return config_from_dict(None)
    return config_from_dict(_load_config_file(path, CalibrationFileError), str(path))


def _calibrate(args: argparse.Namespace) -> int:
    import yaml

    from dataset.calibration import calibrate, config_dict, summary, write_outputs

    cfg = _calibrate_config(args.config)
    if args.dump_config:
        print(yaml.safe_dump(config_dict(cfg), sort_keys=False), end="")
        return 0
    if args.capture is None:
        from rig.capture import CaptureError

        raise CaptureError("a CAPTURE folder is required (see --help)")
    progress, stop = _calibrate_progress(quiet=args.json)
    try:
        run = calibrate(
            args.capture,
            cfg,
            stations=args.station,
            refine_extrinsic=args.refine_extrinsic,
            progress=progress,
        )
        paths = write_outputs(run, created_by=f"lead-calibrate {_version()}")
        if args.mcap:
            from pathlib import Path

            from dataset.scene import calibration_scene

            progress("*", "writing the Foxglove MCAP")
            calibration_scene(run, args.mcap)
            paths.append(Path(args.mcap))
    finally:
        stop()
    report = summary(run)
    if args.json:
        _print_json(report)
    else:
        _print_calibrate_summary(report, paths)
    return 0 if run.all_accepted else 1


def _calibrate_progress(quiet: bool):
    """(callback(station, step), stop): a rich spinner line per step on stderr."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, quiet=quiet)
    bar = Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,  # the summary (or the one-line error) follows it
    )
    task = bar.add_task("starting", total=None)
    bar.start()

    def update(station: str, step: str) -> None:
        where = "" if station == "*" else f"{station}: "
        bar.update(task, description=f"{where}{step}")

    return update, bar.stop


# --- lead-export (Foxglove) ----------------------------------------------------------------------


def export_main(argv: Sequence[str] | None = None) -> int:
    """lead-export DS --sample ID [--sample ID ...] OUT.mcap"""
    parser = _parser(
        "lead-export",
        "Write dataset samples as a Foxglove MCAP: per sample its image, camera calibration,\n"
        "partial depth and ground truth as point clouds in its camera frame (topics /ID/image,\n"
        "/ID/calibration, /ID/partial, /ID/gt). For a calibration: lead-calibrate --mcap.",
    )
    parser.add_argument("dataset", metavar="DS", help="dataset folder")
    parser.add_argument("output", metavar="OUT", help="the .mcap file to write")
    parser.add_argument("--sample", action="append", required=True, metavar="ID",
                        help="a sample id (repeat)")  # fmt: skip
    _add_version(parser)

    def body(args: argparse.Namespace) -> int:
        from dataset.scene import sample_scene
        from dataset.store import StoreError

        if not args.output.lower().endswith(".mcap"):
            raise StoreError(f"lead-export writes an .mcap file, got {args.output!r}")
        counts = sample_scene(args.dataset, args.sample, args.output)
        print(f"lead-export: wrote {sum(counts.values()):,} messages on {len(counts)} topics to "
              f"{args.output}", file=sys.stderr)  # fmt: skip
        return 0

    return _run(body, parser, argv)


def _print_calibrate_summary(report: dict, paths) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"lead-calibrate {report['capture']}")
    # narrow enough for 80 columns: the rest (explained, condition, ...) is in --json and
    # calibration.yaml
    cols = ("station", "verdict", "method", "cons.", "RMSE mm", "95% deg", "95% mm")
    for col in cols:
        table.add_column(
            col, justify="left" if col in ("station", "verdict", "method") else "right"
        )
    for s in report["stations"]:
        rmse = "-" if s["inlier_rmse_m"] is None else f"{s['inlier_rmse_m'] * 1000:.1f}"
        table.add_row(
            s["name"], s["verdict"], s["method"], f"{s['consistency']:.3f}", rmse,
            "-" if s["bound95_deg"] is None else f"{s['bound95_deg']:.4f}",
            "-" if s["bound95_mm"] is None else f"{s['bound95_mm']:.1f}",
        )  # fmt: skip
    console.print(table)
    for s in report["stations"]:
        if s["verdict"] != "accepted":
            console.print(f"rejected {s['name']}: {s['reason']}", soft_wrap=True, markup=False)
    refinement = report.get("extrinsic_refinement")
    if refinement:
        console.print(
            f"T_cam_lidar refinement: {refinement['reason']}", soft_wrap=True, markup=False
        )
    for p in paths:
        console.print(f"wrote {p}", soft_wrap=True, markup=False)
