"""The frames a diagnostic bench scores: a trained checkpoint and every --stride-th frame of the
listed captures of one dataset split (a station's frames are near-duplicates of one view).
Shared by bench_depth_bias.py and bench_stages.py; bad input ends the script with a one-line
error naming it."""

from __future__ import annotations

from pathlib import Path


def open_scored(prog: str, checkpoint: Path, dataset: Path, split: str, captures: str, stride: int):
    """-> (model.inference.LoadedModel, model.data.SubsetSource). captures: comma-separated
    source capture names ("" = all)."""
    from dataset.store import DatasetReader
    from model.data import SubsetSource
    from model.inference import load_checkpoint
    from rig.errors import LeadError

    try:
        model = load_checkpoint(checkpoint)
        reader = DatasetReader(dataset, split)
    except (LeadError, OSError) as err:
        raise SystemExit(f"{prog}: {err}") from None
    caps = {c for c in captures.split(",") if c}
    keep = [i for i, r in enumerate(reader.records) if not caps or r.source.capture in caps]
    source = SubsetSource(reader, keep[::stride])
    if len(source) == 0:
        raise SystemExit(f"{prog}: no {split} frame of captures {sorted(caps)}")
    return model, source
