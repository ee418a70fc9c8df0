"""Build a dataset (docs/dataset-format.md) from rig captures or from KITTI raw data.

    build_dataset(out, captures=[...] | kitti=ROOT, cfg=BuildConfig()) -> BuildSummary

Steps: plan the samples (`dataset.build.plan`) -> skip those already in the manifest with all
their files -> run one task per sample (`dataset.build.tasks`) on an executor (a process pool,
or Ray: `dataset.build.executor`), station frames through the `StationGate` -> append each
finished sample's manifest line -> sort the manifest, write the split files and the dataset
card.

Safety and resumability: a task writes its files under temporary names and renames them; only
the parent process appends manifest lines, after the task returned with every file in place.
A build killed at any point (Ctrl-C, SIGKILL) leaves no line for a partial sample, and a rerun
redoes exactly the samples without a line. A task that fails on bad input reports its error,
is counted, and the build goes on.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from dataset import card, store
from dataset.build.config import BuildConfig
from dataset.build.executor import EXECUTORS
from dataset.build.plan import KittiTask, LeadTask, Plan, plan_capture, plan_kitti
from dataset.build.station_view import StationGate, clear_station_cache
from dataset.build.tasks import Stats, TaskResult
from dataset.calibration.calibration_file import CalibrationFile
from dataset.errors import BuildError
from rig.files import remove_stale_temporaries


@dataclass(frozen=True)
class BuildSummary:
    """What a build did. failures: (sample id, error) of the samples that could not be built."""

    out: Path
    planned: int
    built: int
    skipped: int
    failed: int
    failures: tuple[tuple[str, str], ...]
    splits: dict[str, int]
    seconds: float
    notes: tuple[str, ...] = ()
    task_seconds: float = 0.0

    @property
    def samples_per_s(self) -> float:
        return self.built / self.seconds if self.seconds > 0 else 0.0


_CARD_STATS_MAX = 100_000  # depth maps whose card figures the build keeps (others are read)

# progress of a build: (stage "build" or "finish", done, total, the sample's result or None)
BuildCallback = Callable[[str, int, int, TaskResult | None], None]


def build_dataset(
    out: str | Path,
    *,
    captures: Sequence[str | Path] = (),
    kitti: str | Path | None = None,
    cfg: BuildConfig | None = None,
    calibrations: dict[str, CalibrationFile] | None = None,
    progress: BuildCallback | None = None,
) -> BuildSummary:
    """Build (or resume) the dataset in `out` from rig captures and/or a KITTI raw tree.

    calibrations: {capture folder: CalibrationFile} to use instead of the captures'
    calibration.yaml (tests, or a calibration kept elsewhere). progress(stage, done, total,
    result) is called as samples finish ("build") and for the final steps ("finish").
    """
    if not captures and kitti is None:
        raise BuildError("nothing to build: give capture folders and/or a KITTI root")
    cfg = cfg or BuildConfig()
    t0 = time.perf_counter()
    # Everything that can refuse the inputs runs before the first file is written: a refused
    # build leaves `out` as it found it.
    out = Path(out)
    store.check_dataset_folder(out)
    done_ids = _done_ids(out)
    executor = EXECUTORS[cfg.executor](cfg.workers, cfg.in_flight_per_worker, cfg.ray_address)
    plans: list[Plan] = []
    if kitti is not None:
        plans.append(plan_kitti(kitti, cfg))
    for c in captures:
        calib = None if calibrations is None else calibrations.get(str(c))
        plans.append(plan_capture(c, cfg, calib, skip=done_ids.__contains__))
    planned = {i for p in plans for i in p.ids}
    if len(planned) != sum(p.total for p in plans):
        raise BuildError(
            f"sample id {_first_repeated(plans)!r} comes from two sources (two captures with "
            "the same folder name?): sample ids must be unique"
        )
    out = store.init_dataset(out)
    remove_stale_temporaries(out)
    # Views left by a killed build are not trusted: a station's frame files may have changed
    # since. Remaking them costs a resume one view per station.
    clear_station_cache(out)
    report: BuildCallback = progress or (lambda *a: None)
    with store.ManifestWriter(out) as manifest:
        done_ids |= _done_ids(out)  # now under the lock: what another build finished counts
        to_run = planned - done_ids
        total, skipped = len(planned), len(planned) - len(to_run)

        def todo() -> Iterator[LeadTask | KittiTask]:
            for p in plans:
                for t in p.tasks():
                    if t.sample_id in to_run:
                        yield t

        built, task_s = 0, 0.0
        failures: list[tuple[str, str]] = []
        stats: Stats = {}  # for the card; a few hundred bytes a map, so only so many
        report("build", 0, len(to_run), None)
        gate = StationGate(todo())
        for res in executor.run(gate, str(out), cfg):
            gate.finished(res.sample_id, ok=res.record is not None)
            task_s += res.seconds
            if res.record is not None and not store.complete_records(out, [res.record]):
                res = TaskResult(res.sample_id, None, "files missing after the task", res.seconds)
            if res.record is None:
                failures.append((res.sample_id, res.error or "unknown error"))
            else:
                manifest.append(res.record)
                built += 1
                if len(stats) < _CARD_STATS_MAX:
                    stats.update(res.stats)
            report("build", built + len(failures), len(to_run), res)
        report("finish", 0, 1, None)
        records = sorted(store.complete_records(out, store.read_manifest(out)), key=lambda r: r.id)
        manifest.rewrite(records)
        counts = store.write_splits(out, records)
    clear_station_cache(out)
    card.write_card(
        out, records, pictures=cfg.card.pictures, histogram_samples=cfg.card.histogram_samples,
        stats=stats,
    )  # fmt: skip
    report("finish", 1, 1, None)
    return BuildSummary(
        out=out, planned=total, built=built, skipped=skipped, failed=len(failures),
        failures=tuple(failures), splits=counts, seconds=time.perf_counter() - t0,
        notes=tuple(n for p in plans for n in p.notes), task_seconds=task_s,
    )  # fmt: skip


def _done_ids(out: Path) -> set[str]:
    """The samples of the manifest in `out` whose files all exist (none without a manifest)."""
    if not (out / store.MANIFEST_FILE).is_file():
        return set()
    return {r.id for r in store.complete_records(out, store.read_manifest(out))}


def _first_repeated(plans: Sequence[Plan]) -> str:
    seen: set[str] = set()
    for p in plans:
        for i in p.ids:
            if i in seen:
                return i
            seen.add(i)
    raise AssertionError("no sample id is repeated")
