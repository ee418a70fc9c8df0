"""Checkpoints: foreign and damaged files are refused, a stored config of an earlier version is
migrated (`lead-eval` of an old model.pt, `--from-teacher`, `--resume`), and a teacher is taken
only from a finished teacher phase of the same teacher settings."""

from __future__ import annotations

import pytest
import torch

from model.checkpoints import latest_checkpoint, load_state, load_teacher
from model.errors import ModelError
from model.inference import load_checkpoint
from model.train import train
from tests.model.helpers import micro_config, old_layout, same_weights
from tests.model.synthetic import SynthSource


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(v, b[k]) for k, v in a.items())


def test_load_state_rejects_foreign_and_corrupt_files(tmp_path):
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="expected a lead checkpoint"):
        load_state(tmp_path / "other.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="not a loadable checkpoint"):
        load_state(tmp_path / "bad.pt")


def test_a_run_saved_before_a_setting_existed_resumes_at_its_default(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=0)
    train(cfg, SynthSource([0], frames=2), tmp_path / "run", stop_after=2)
    ck = latest_checkpoint(tmp_path / "run")
    state = torch.load(ck, weights_only=True)
    del state["config"]["extensions"]["loss"]["w_travel"]  # a checkpoint from before it
    torch.save(state, ck)
    assert train(cfg, SynthSource([0], frames=2), tmp_path / "run", resume=True).exists()


def test_a_teacher_from_a_training_checkpoint_at_the_end_of_its_phase(tmp_path):
    cfg = micro_config(teacher_steps=2, generator_steps=2)
    full = train(cfg, SynthSource([0], frames=2), tmp_path / "full")
    cut = train(cfg, SynthSource([0], frames=2), tmp_path / "cut", stop_after=2)
    teacher, pose, step = load_teacher(cut, cfg)
    ref = torch.load(full, weights_only=True)["models"]
    assert step == 2 and _same(teacher, ref["teacher"]) and _same(pose, ref["pose"])


def test_a_teacher_from_other_settings_or_an_unfinished_phase_is_refused(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=1)
    cut = train(cfg, SynthSource([0], frames=2), tmp_path / "cut", stop_after=2)
    with pytest.raises(ModelError, match=r"teacher phase is unfinished \(step 2 of 3\)"):
        load_teacher(cut, cfg)
    other = micro_config(teacher_steps=3, generator_steps=1, loss={"w_part": 2.0})
    with pytest.raises(ModelError, match=r"loss\.w_part \(1\.0 there, 2\.0 here\)"):
        load_teacher(cut, other)
    with pytest.raises(ModelError, match="no such checkpoint"):
        load_teacher(tmp_path / "none.pt", cfg)
    empty = torch.load(cut, weights_only=True)
    empty.update(step=3, models={})
    torch.save(empty, tmp_path / "empty.pt")
    with pytest.raises(ModelError, match="holds no teacher and pose network weights"):
        load_teacher(tmp_path / "empty.pt", cfg)
    with pytest.raises(ModelError, match="teacher phase is unfinished"):  # nothing is written
        train(cfg, SynthSource([0], frames=2), tmp_path / "refused", teacher_from=cut)
    assert not (tmp_path / "refused" / "teacher.json").exists()


def _restore_layout(path, mutate) -> None:
    state = torch.load(path, weights_only=True)
    state["config"] = mutate(state["config"])
    torch.save(state, path)


def test_a_run_of_the_layout_before_extensions_evaluates_resumes_and_lends_its_teacher(tmp_path):
    cfg = micro_config(teacher_steps=2, generator_steps=2)
    full = train(cfg, SynthSource([0], frames=2), tmp_path / "full")
    cut = train(cfg, SynthSource([0], frames=2), tmp_path / "cut", stop_after=3)
    for path in (full, cut):
        _restore_layout(path, old_layout)
    assert "extensions" not in torch.load(full, weights_only=True)["config"]
    assert load_checkpoint(full).config == cfg  # lead-eval
    teacher, _, _ = load_teacher(full, cfg)  # --from-teacher
    assert _same(teacher, torch.load(full, weights_only=True)["models"]["teacher"])
    resumed = train(cfg, SynthSource([0], frames=2), tmp_path / "cut", resume=True)  # --resume
    same_weights(resumed, full)


def test_a_stored_config_of_a_removed_option_is_refused_by_name(tmp_path):
    cfg = micro_config(teacher_steps=1, generator_steps=0)
    path = train(cfg, SynthSource([0], frames=2), tmp_path / "run")

    def measured(dump):
        out = old_layout(dump)
        out["model"]["mix_support"] = "measured"
        return out

    _restore_layout(path, measured)
    with pytest.raises(ModelError, match=r"model\.mix_support = 'measured', an option this"):
        load_checkpoint(path)
