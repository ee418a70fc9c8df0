"""Checkpoints: foreign and damaged files are refused, a stored config of an earlier version is
migrated (`lead-eval` of an old model.pt, `--from-teacher`, `--resume`), and a teacher is taken
only from a finished teacher phase of the same teacher settings."""

from __future__ import annotations

import json

import pytest
import torch

from model.checkpoints import latest_checkpoint, load_state, load_teacher, model_state
from model.errors import ModelError
from model.inference import load_checkpoint
from model.networks import LeadModels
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


def _damaged(state: dict, damage: str) -> dict:
    """A copy of a model.pt state with one kind of damage."""
    out = {**state, "config": json.loads(json.dumps(state["config"]))}
    out["models"] = {k: dict(v) for k, v in state["models"].items()}
    teacher = out["models"]["teacher"]
    first = next(iter(teacher))
    if damage == "another config":
        out["config"]["model"]["encoder_width"] *= 2
    elif damage == "a key missing":
        del teacher[first]
    elif damage == "a foreign key":
        teacher["extra.weight"] = torch.zeros(1)
    elif damage == "no generator":
        del out["models"]["generator"]
    elif damage == "NaN weights":
        teacher[first] = torch.full_like(teacher[first], float("nan"))
    elif damage == "no config":
        del out["config"]
    elif damage == "models not a mapping":
        out["models"] = "teacher"
    return out


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("another config", r"teacher: its weights do not fit its config: \d+ of another shape "
                           r"\(first encoder\.conv1\.weight: \[8, 8, 7, 7\] stored, \[16,"),
        ("a key missing", r"teacher: .* 1 missing \(first "),
        ("a foreign key", r"teacher: .* 1 unexpected \(first extra\.weight\)"),
        ("no generator", r"generator: no weights stored"),
        ("NaN weights", r"teacher: .* 1 not finite"),
        ("no config", r"a damaged checkpoint: no valid config"),
        ("models not a mapping", r"a damaged checkpoint: no valid models"),
    ],
)  # fmt: skip
def test_weights_are_checked_against_their_config_before_loading(tmp_path, damage, message):
    cfg = micro_config()
    state = model_state(LeadModels(cfg), cfg, 7)
    torch.save(_damaged(state, damage), tmp_path / "model.pt")
    with pytest.raises(ModelError, match=message) as err:
        load_checkpoint(tmp_path / "model.pt")
    assert "\n" not in str(err.value)


def test_a_training_checkpoint_with_a_foreign_optimiser_state_is_refused(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=0)
    train(cfg, SynthSource([0], frames=2), tmp_path / "run", stop_after=2)
    ck = latest_checkpoint(tmp_path / "run")
    state = torch.load(ck, weights_only=True)
    state["optimisers"] = {"teacher": {"state": {}, "param_groups": []}}
    torch.save(state, ck)
    with pytest.raises(ModelError, match=r"step_0000002\.pt: its optimiser or RNG state does not"):
        train(cfg, SynthSource([0], frames=2), tmp_path / "run", resume=True)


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
