"""lead-eval's rows: the paper's compositions always, the kept ones only for a keeping model."""

from __future__ import annotations

from dataset.store import DatasetReader
from model.config import eval_config
from model.evaluate import FULL, FULL_KEPT, KEPT, evaluate
from tests.model.helpers import micro_model
from tests.model.synthetic import write_dataset


def test_kept_rows_only_for_a_model_that_keeps(tmp_path):
    write_dataset(tmp_path / "ds", [1], [2], frames=2)
    source = DatasetReader(tmp_path / "ds", "test")
    cfg = eval_config({"n_panels": 0, "n_bootstrap": 100})
    paper = evaluate(micro_model(False), source, cfg)
    kept = evaluate(micro_model(True), source, cfg)
    assert not set(KEPT) & set(paper.table)
    assert set(kept.table) == set(paper.table) | set(KEPT)
    # The kept rows sit after the full model's; they have uncertainty and comparisons.
    names = list(kept.table)
    assert names[names.index(FULL) + 1 : names.index(FULL) + 3] == list(KEPT)
    assert set(kept.sparsification) == {"STN+PPG", FULL, *KEPT}
    assert f"{FULL_KEPT} vs STN+PPG+keep" in kept.comparisons
    assert f"{FULL_KEPT} vs STN+PPG+keep" not in paper.comparisons
    # The paper's rows of the same weights do not depend on keep_measured.
    for name in ("STN", "STN+PPG", FULL, "MonoDepth2-P"):
        assert kept.table[name] == paper.table[name], name
