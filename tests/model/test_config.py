"""The training config: presets, the phase every setting declares and the key sets derived from
it, and the migration of configs stored before `extensions`."""

from __future__ import annotations

import pytest

from model.checkpoints import flat_keys
from model.config import (
    GENERATOR_PHASE_KEYS,
    PRESETS,
    RESUME_FREE_KEYS,
    TrainConfig,
    migrate_stored_config,
    train_config,
)
from model.errors import ModelError
from tests.model.helpers import old_layout


def test_the_defaults_are_the_paper_s_method_with_every_extension_off():
    ext = TrainConfig().extensions
    assert not any(ext.model.model_dump().values())
    assert ext.loss.part_input_keep is None and ext.loss.gen_part_input_keep is None
    assert ext.loss.w_gen_part == ext.loss.w_travel == ext.loss.automask_after == 0


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_is_a_valid_config(preset):
    assert isinstance(train_config(preset), TrainConfig)


def test_the_phase_key_sets_are_derived_from_the_fields():
    # The machine's settings may change on resume; the generator phase's on an earlier teacher.
    assert {
        "device",
        "threads",
        "checkpoint_every",
        "keep_checkpoints",
        "log_every",
        "data.num_workers",
    } == RESUME_FREE_KEYS
    generator = {
        "amp",
        "model.dropout",
        "model.n_stages",
        "model.n_samples",
        "model.pdc_lambda",
        "model.disc_width",
        "loss.w_peg",
        "loss.w_pseudo",
        "loss.pseudo_ssim_weight",
        "loss.w_gan",
        "loss.disc_depth_scale",
        "loss.disc_size_scale",
        "optim.disc_lr",
        "optim.generator_steps",
        "extensions.model.keep_measured",
        "extensions.model.generator_full_res_skip",
        "extensions.model.generator_return_mask",
        "extensions.model.stage_norm",
        "extensions.loss.gen_part_input_keep",
        "extensions.loss.w_gen_part",
    }
    assert RESUME_FREE_KEYS | generator == GENERATOR_PHASE_KEYS


def test_generator_phase_keys_are_config_keys_the_teacher_phase_does_not_read():
    keys = set(flat_keys(TrainConfig().model_dump(mode="json")))
    assert keys >= GENERATOR_PHASE_KEYS, GENERATOR_PHASE_KEYS - keys
    teacher_phase = {
        "seed",
        "optim.lr",
        "optim.teacher_steps",
        "loss.w_part",
        "model.scales",
        "extensions.loss.part_input_keep",
        "extensions.loss.w_travel",
        "extensions.loss.automask_after",
    }
    assert not GENERATOR_PHASE_KEYS & teacher_phase


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_a_config_stored_before_extensions_migrates_to_the_same_config(preset):
    new = train_config(preset).model_dump(mode="json")
    old = old_layout(new)
    assert (
        "extensions" not in old
        and old["model"]["keep_measured"] == new["extensions"]["model"]["keep_measured"]
    )
    migrated = migrate_stored_config(old, "old.pt")
    assert TrainConfig.model_validate(migrated).model_dump(mode="json") == new
    assert "keep_measured" in old["model"]  # the stored dump itself is not changed
    assert migrate_stored_config(new, "new.pt") == new  # this layout passes as it is
    assert migrate_stored_config(None, "x") is None


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("model.mix_support", "crop"),
        ("model.teacher_full_res_skip", True),
        ("loss.peg_scale_pose", False),
    ],
)
def test_a_removed_option_at_another_value_is_refused_by_name(key, value):
    old = old_layout(train_config("cpu").model_dump(mode="json"))
    section, name = key.split(".")
    old[section][name] = value
    with pytest.raises(ModelError, match=rf"old.pt: trained with {key} = {value!r}"):
        migrate_stored_config(old, "old.pt")


def test_settings_outside_the_layout_are_still_errors():
    with pytest.raises(ModelError, match="keep_measured"):
        train_config(None, {"model": {"keep_measured": True}})


def test_a_settings_file_with_a_moved_key_names_its_new_path():
    with pytest.raises(ModelError, match=r"loss\.w_travel is now extensions\.loss\.w_travel"):
        train_config("cpu", {"loss": {"w_travel": 0.1}})
