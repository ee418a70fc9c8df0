"""lead-train and lead-eval end to end on a synthetic dataset in the store's format."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

import cli
from dataset.store import DatasetReader
from model.inference import load_checkpoint, predict
from tests.model.helpers import MICRO_MODEL
from tests.model.synthetic import write_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "ds", [0, 1], [7], frames=2)


def _micro_yaml(path, teacher=2, generator=2):
    cfg = {
        "threads": 1,
        "model": {**MICRO_MODEL, "decoder_channels": list(MICRO_MODEL["decoder_channels"])},
        "data": {"batch_size": 2},
        "optim": {"teacher_steps": teacher, "generator_steps": generator},
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_dump_config_is_strict_yaml(capsys, tmp_path):
    assert cli.train_main(["--preset", "paper", "--dump-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["model"]["n_stages"] == 5 and cfg["model"]["n_samples"] == 5
    assert cfg["loss"]["disc_depth_scale"] == [0.8, 1.2] and cfg["loss"]["disc_size_scale"] == [
        0.5,
        1.8,
    ]
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  n_stage: 3\n")
    assert cli.train_main(["--config", str(bad), "--dump-config"]) == 2
    assert "n_stage" in capsys.readouterr().err


def test_train_from_a_missing_teacher_is_a_one_line_error(ds, tmp_path, capsys):
    cfg = _micro_yaml(tmp_path / "micro.yaml")
    argv = [str(ds), "--out", str(tmp_path / "run"), "--config", str(cfg)]
    assert cli.train_main([*argv, "--from-teacher", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "none.pt: no such checkpoint" in err and len(err.splitlines()) == 1


def test_train_from_a_teacher_of_an_unknown_config_is_one_line(ds, tmp_path, capsys):
    import torch

    from model.checkpoints import CHECKPOINT_FORMAT

    old = tmp_path / "old.pt"
    cfg = {"model": {"no_such_key": 1.0}}
    state = {"format": CHECKPOINT_FORMAT, "kind": "model", "config": cfg, "models": {}, "step": 0}
    torch.save(state, old)
    argv = [str(ds), "--out", str(tmp_path / "run"), "--from-teacher", str(old)]
    assert cli.train_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "old.pt: its config is not valid" in err and "no_such_key" in err
    assert len(err.splitlines()) == 1


def test_a_travel_loss_on_a_dataset_without_travel_is_noted(tmp_path, capsys):
    ds = write_dataset(tmp_path / "ds", [0], [], frames=2, travel=False)
    over = yaml.safe_load(_micro_yaml(tmp_path / "micro.yaml", 1, 0).read_text())
    over["extensions"] = {"loss": {"w_travel": 0.1}}
    (tmp_path / "travel.yaml").write_text(yaml.safe_dump(over))
    argv = [str(ds), "--out", str(tmp_path / "run"), "--config", str(tmp_path / "travel.yaml")]
    assert cli.train_main(argv) == 0
    err = capsys.readouterr().err
    assert "loss.w_travel is 0.1 but no train sample records travel_m" in err


def test_train_then_eval(ds, tmp_path, capsys):
    run = tmp_path / "run"
    cfg = _micro_yaml(tmp_path / "micro.yaml")
    assert (
        cli.train_main([str(ds), "--out", str(run), "--preset", "tiny", "--config", str(cfg)]) == 0
    )
    assert (run / "model.pt").exists()
    capsys.readouterr()
    out = tmp_path / "eval"
    assert cli.eval_main([str(run / "model.pt"), str(ds), "--json", "--out", str(out)]) == 0
    table = json.loads(capsys.readouterr().out)
    assert set(table) >= {
        "STN",
        "STN+PPG",
        "STN+PPG+PDC",
        "STN+PPG+keep",  # the tiny preset keeps the measured depth: what `predict` returns
        "STN+PPG+PDC+keep",
        "IP-Basic",
        "MonoDepth2-P",
        "Teacher-M",
        "Teacher-F",
    }
    assert set(table["STN+PPG+PDC"]) == {"all", "outside"}
    assert set(table["STN+PPG+PDC"]["outside"]) == {"<80m", ">80m", "all"}
    assert table["IP-Basic"]["all"]["all"]["n_images"] == 2
    assert "ause_rmse" in table["STN+PPG+PDC"]["all"]["all"]
    assert (out / "results.md").read_text().count("## Region:") == 2
    assert "Ground truth scored: 0.001 to 500 m." in (out / "results.md").read_text()
    assert json.loads((out / "results.json").read_text()) == table
    # The dropout samples are seeded per image: the same table again, to the last digit.
    assert cli.eval_main([str(run / "model.pt"), str(ds), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == table
    panels = sorted((out / "panels").glob("*.png"))
    assert len(panels) == 2
    import cv2

    assert cv2.imread(str(panels[0])).shape == (64, 96 * 5, 3)
    # The inference API on a stored sample.
    model = load_checkpoint(run / "model.pt")
    s = DatasetReader(ds, "test").sample(0)
    pred = predict(model, s.image, s.partial_depth, s.K)
    assert pred.depth.shape == s.image.shape[:2] and pred.uncertainty.shape == s.image.shape[:2]
    assert np.isfinite(pred.depth).all() and (pred.uncertainty >= 0).all()
    on = s.partial_depth > 0  # the tiny preset keeps the returns, at the image's size too
    assert on.any() and np.array_equal(pred.depth[on], s.partial_depth[on].astype(np.float32))
    # The ground-truth cap from the command line: 0 scores all of it; a negative one is refused.
    assert cli.eval_main([str(run / "model.pt"), str(ds), "--max-gt-depth", "0"]) == 0
    assert "(no cap)" in capsys.readouterr().out
    # A cap inside the scene's depths reaches every scored path: the rows, the M and F scales'
    # medians and the AUSE curves.
    gts = [DatasetReader(ds, "test").sample(i).gt for i in range(2)]
    cap = float(np.median(np.concatenate([g[np.isfinite(g) & (g > 0)] for g in gts])))
    assert (
        cli.eval_main([str(run / "model.pt"), str(ds), "--json", "--max-gt-depth", str(cap)]) == 0
    )
    capped = json.loads(capsys.readouterr().out)
    for name in ("STN+PPG+PDC", "IP-Basic", "Teacher-M", "Teacher-F"):
        assert capped[name]["all"]["all"]["rmse"] != table[name]["all"]["all"]["rmse"], name
    assert (
        capped["STN+PPG+PDC"]["all"]["all"]["ause_rmse"]
        != table["STN+PPG+PDC"]["all"]["all"]["ause_rmse"]
    )
    # The paired comparisons: each step of the ablation scored image by image; on the same
    # images the mean difference is the difference of the table's means.
    comp = json.loads((out / "comparisons.json").read_text())
    assert set(comp) == {
        "STN+PPG vs STN",
        "STN+PPG+PDC vs STN+PPG",
        "STN+PPG+PDC vs MonoDepth2-P",
        "STN+PPG+PDC vs IP-Basic",
        "STN+PPG+PDC+keep vs STN+PPG+keep",
        "STN+PPG+PDC+keep vs STN+PPG+PDC",
        "STN+PPG+PDC+keep vs MonoDepth2-P",
        "STN+PPG+PDC+keep vs IP-Basic",
    }
    # The paper's rows and the kept ones are different compositions of one model.
    assert (
        table["STN+PPG+PDC+keep"]["all"]["all"]["rmse"]
        != table["STN+PPG+PDC"]["all"]["all"]["rmse"]
    )
    assert "ause_rmse" in table["STN+PPG+PDC+keep"]["all"]["all"]
    step = comp["STN+PPG+PDC vs STN+PPG"]["all"]["rmse"]
    assert step["n_images"] == 2 and step["n_groups"] >= 1
    want = table["STN+PPG+PDC"]["all"]["all"]["rmse"] - table["STN+PPG"]["all"]["all"]["rmse"]
    assert step["diff"] == pytest.approx(want)
    assert "## Paired differences" in (out / "results.md").read_text()
    # Errors by distance from the input: the footprint bin holds every scored image.
    far = json.loads((out / "by_distance.json").read_text())
    assert list(far["bins"]) == ["inside", "0-0.1", "0.1-0.2", "0.2-0.3", ">0.3"]
    assert far["bins"][">0.3"] == [0.3, None]
    assert far["methods"]["STN+PPG+PDC"]["inside"]["n_images"] == 2
    assert set(far["methods"]) == set(table)
    assert "## Error by distance from the input" in (out / "results.md").read_text()
    scored = json.loads((out / "scored.json").read_text())
    assert scored["gt_max_depth_m"] == 500.0 and scored["n_images"] == 2
    assert cli.eval_main([str(run / "model.pt"), str(ds), "--max-gt-depth", "-5"]) == 2
    assert "max_gt_depth" in capsys.readouterr().err
    # Resuming a finished run is a no-op that returns the model.
    assert cli.train_main([str(ds), "--out", str(run), "--resume"]) == 0


def test_eval_reports_a_missing_checkpoint(ds, capsys):
    assert cli.eval_main(["/nonexistent/model.pt", str(ds)]) == 2
    assert "no such file" in capsys.readouterr().err
