"""Training: losses fall when overfitting one batch, checkpoints load with weights_only=True,
and a run killed after a checkpoint resumes to exactly the uninterrupted result."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from model.data import FrameDataset, StepBatches, make_loader
from model.errors import ModelError
from model.losses import travel_loss
from model.pose import pose_matrices
from model.ppg import crop, stage_boxes
from model.train import (
    LeadModels,
    crop_partial_input,
    discriminator_losses,
    generator_losses,
    latest_checkpoint,
    load_state,
    load_teacher,
    start_generator,
    teacher_losses,
    train,
)
from tests.model.helpers import micro_config
from tests.model.synthetic import SynthSource

ROOT = Path(__file__).resolve().parents[2]


def _batch(cfg, seed=0):
    ds = FrameDataset(SynthSource([seed], frames=2), cfg.data.height, cfg.data.width, augment=False)
    return next(iter(make_loader(ds, StepBatches(len(ds), 2, 0, 0, 1), 0)))


def _falls(losses: list[float]) -> bool:
    return sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3


def test_teacher_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    cfg = micro_config()
    models, batch = LeadModels(cfg), _batch(cfg)
    opt = torch.optim.Adam([*models.teacher.parameters(), *models.pose.parameters()], lr=2e-3)
    losses = []
    for _ in range(25):
        loss, logs = teacher_losses(models, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(logs["loss"])
    assert _falls(losses), losses


def test_travel_loss_holds_the_pose_translation_to_the_metres_driven():
    cfg0 = micro_config()
    cfg = micro_config(loss={"w_travel": 0.5})
    torch.manual_seed(0)
    models, batch = LeadModels(cfg), _batch(cfg)
    torch.manual_seed(1)
    base, logs0 = teacher_losses(models, batch, cfg0)
    torch.manual_seed(1)
    total, logs = teacher_losses(models, batch, cfg)
    assert "travel" not in logs0
    assert float((total - base).detach()) == pytest.approx(0.5 * logs["travel"], rel=1e-5)
    # The synthetic camera steps 0.6 m a frame: the pose network, trained on the travel term
    # alone, learns that scale.
    opt = torch.optim.Adam(models.pose.parameters(), lr=1e-2)
    for _ in range(60):
        _, t_p = models.pose(batch.frames[:, 0], batch.frames[:, 1])
        _, t_n = models.pose(batch.frames[:, 1], batch.frames[:, 2])
        loss = travel_loss([t_p, t_n], batch.travel)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        _, t_n = models.pose(batch.frames[:, 1], batch.frames[:, 2])
    assert torch.allclose(t_n.norm(dim=1), torch.full((2,), 0.6), atol=0.05), t_n.norm(dim=1)


def test_crop_partial_input_keeps_one_box_inside_the_measured_extent():
    partial = torch.zeros(3, 1, 12, 14)
    partial[:, :, 2:10, 3:11] = 7.0  # an 8 x 8 extent
    partial[2] = 0.0  # an image without measurements stays empty
    torch.manual_seed(1)
    out = crop_partial_input(partial, (0.5, 1.0))
    for k in range(2):
        on = torch.nonzero(out[k, 0])
        (y0, x0), (y1, x1) = on.min(0).values.tolist(), on.max(0).values.tolist()
        assert y0 >= 2 and x0 >= 3 and y1 <= 9 and x1 <= 10  # inside the extent
        assert 4 <= y1 - y0 + 1 <= 8 and 4 <= x1 - x0 + 1 <= 8  # half to all of each side
        assert len(on) == (y1 - y0 + 1) * (x1 - x0 + 1)  # one solid box
        assert (out[k][out[k] > 0] == 7.0).all()  # values kept, none invented
    assert not out[2].any()
    full = crop_partial_input(partial, (1.0, 1.0))
    assert torch.equal(full, partial)


def test_generator_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    cfg = micro_config(model={"dropout": 0.05})
    models, batch = LeadModels(cfg), _batch(cfg)
    models.teacher.eval()
    models.pose.eval()
    start_generator(models)
    # 1e-3: at 2e-3 Adam overshoots the log-depth pseudo loss after ~10 steps on one batch.
    g_opt = torch.optim.Adam(models.generator.parameters(), lr=1e-3)
    d_opt = torch.optim.Adam(models.discs.parameters(), lr=1e-4)
    losses = []
    for _ in range(20):
        loss, logs, pairs = generator_losses(models, batch, cfg)
        g_opt.zero_grad()
        loss.backward()
        g_opt.step()
        d_loss = discriminator_losses(models, pairs, cfg)
        d_opt.zero_grad()
        d_loss.backward()
        d_opt.step()
        losses.append(logs["photo"] + logs["pseudo"])
    assert _falls(losses), losses


def test_generator_input_crop_changes_the_propagation_not_the_pseudo_target():
    torch.manual_seed(0)
    plain_cfg = micro_config(model={"dropout": 0.0}, loss={"gen_part_input_keep": None})
    crop_cfg = micro_config(model={"dropout": 0.0}, loss={"gen_part_input_keep": (0.3, 0.3)})
    same_cfg = micro_config(model={"dropout": 0.0}, loss={"gen_part_input_keep": (1.0, 1.0)})
    models, batch = LeadModels(plain_cfg), _batch(plain_cfg)
    models.eval()
    with torch.no_grad():
        _, plain, pairs = generator_losses(models, batch, plain_cfg)
        _, same, _ = generator_losses(models, batch, same_cfg)  # the whole input kept
        _, cropped, crop_pairs = generator_losses(models, batch, crop_cfg)
    for k in ("photo", "pseudo", "scale"):  # "adv": the discriminator's random augmentation
        assert same[k] == pytest.approx(plain[k], rel=1e-4), k
    assert cropped["scale"] == pytest.approx(plain["scale"])  # s from the whole partial depth
    # Stage 1's real sample is the partial depth in box 0, now the cropped input's smaller box.
    assert crop_pairs[0][1].shape[-1] < pairs[0][1].shape[-1]
    assert cropped["pseudo"] != pytest.approx(plain["pseudo"])


def test_generator_stages_pass_on_the_measured_depth_with_keep_measured():
    torch.manual_seed(0)
    cfgs = {
        keep: micro_config(
            model={"dropout": 0.0, "keep_measured": keep}, loss={"gen_part_input_keep": None}
        )
        for keep in (False, True)
    }
    models, batch = LeadModels(cfgs[True]), _batch(cfgs[True])
    models.eval()
    boxes = stage_boxes(batch.partial > 0, cfgs[True].model.n_stages)
    real = {}
    with torch.no_grad():
        for keep, cfg in cfgs.items():
            _, _, pairs = generator_losses(models, batch, cfg)
            # pairs[1][1]: the depth stage 1 passed on to stage 2 (the discriminator's real).
            real[keep] = (pairs[1][1], crop(batch.partial, boxes[1]))
    kept, part = real[True]
    on = part > 0
    assert on.any() and torch.equal(kept[on], part[on])
    free, _ = real[False]
    assert not torch.allclose(free[on], part[on], rtol=1e-3)
    assert torch.equal(kept[~on], free[~on])  # only the measured pixels change


def test_generator_measured_mix_support_changes_only_the_later_stages():
    # With the input crop on (as in the presets), so the measured depth must be the cropped
    # input's: the whole partial depth would change stage 1's mix too.
    cfgs = {
        sup: micro_config(
            model={"dropout": 0.0, "mix_support": sup}, loss={"gen_part_input_keep": (0.3, 0.3)}
        )
        for sup in ("overlap", "measured")
    }
    models, batch = LeadModels(cfgs["overlap"]), _batch(cfgs["overlap"])
    models.eval()
    out = {}
    with torch.no_grad():
        for sup, cfg in cfgs.items():
            torch.manual_seed(3)  # the same input crop for both
            out[sup] = generator_losses(models, batch, cfg)
    (_, a, pa), (_, b, pb) = out["overlap"], out["measured"]
    # pairs[1][1]: D_1, the whole depth stage 1 passed on to stage 2.
    assert torch.equal(pa[1][1], pb[1][1])
    assert math.isfinite(b["photo"]) and math.isfinite(b["pseudo"])
    assert b["pseudo"] != pytest.approx(a["pseudo"], rel=1e-6)


def test_generator_partial_loss_scores_the_measurements_hidden_from_its_input():
    torch.manual_seed(0)
    off = micro_config(
        model={"dropout": 0.0}, loss={"gen_part_input_keep": (0.3, 0.3), "w_gen_part": 0.0}
    )
    on = micro_config(
        model={"dropout": 0.0}, loss={"gen_part_input_keep": (0.3, 0.3), "w_gen_part": 2.0}
    )
    models, batch = LeadModels(off), _batch(off)
    models.eval()
    torch.manual_seed(1)
    base, logs_off, _ = generator_losses(models, batch, off)
    torch.manual_seed(1)  # the same input crop and discriminator augmentation
    total, logs_on, _ = generator_losses(models, batch, on)
    assert "partial" not in logs_off and logs_on["partial"] > 0
    assert total.item() == pytest.approx(base.item() + 2.0 * logs_on["partial"], rel=1e-4)
    models.generator.zero_grad()
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in models.generator.parameters())


def test_generator_photometric_pose_is_scaled_by_s_unless_told_not_to(monkeypatch):
    seen = []

    def spy(poses, translation_scale=1.0):
        seen.append(translation_scale)
        return pose_matrices(poses, translation_scale)

    monkeypatch.setattr("model.train.pose_matrices", spy)
    cfgs = {
        v: micro_config(model={"dropout": 0.0}, loss={"peg_scale_pose": v}) for v in (True, False)
    }
    models, batch = LeadModels(cfgs[True]), _batch(cfgs[True])
    models.eval()
    # A teacher of another scale than the returns, so that s is not 1.
    batch.partial.mul_(3.0)
    out = {}
    with torch.no_grad():
        for v, cfg in cfgs.items():
            torch.manual_seed(2)
            out[v] = generator_losses(models, batch, cfg)[1]
    scaled, plain = seen
    assert isinstance(scaled, torch.Tensor) and scaled.shape == (batch.partial.shape[0],)
    assert torch.all((scaled - 1).abs() > 0.1)
    assert scaled.mean().item() == pytest.approx(out[True]["scale"], rel=1e-5)
    assert plain == 1.0
    # Only the warp changes: the pseudo target is s D_t either way.
    assert out[False]["pseudo"] == pytest.approx(out[True]["pseudo"], rel=1e-6)
    assert out[False]["photo"] != pytest.approx(out[True]["photo"], rel=1e-6)


def test_generator_with_the_full_res_skip_starts_as_the_teacher_and_trains_the_skip():
    torch.manual_seed(0)
    cfg = micro_config(model={"dropout": 0.0, "generator_full_res_skip": True})
    models, batch = LeadModels(cfg), _batch(cfg)
    models.eval()
    rgb, part = batch.frames[:, 1], batch.partial
    with torch.no_grad():
        teacher = models.teacher(rgb, part)[0]
        assert not torch.allclose(models.generator(rgb, part)[0], teacher)
        start_generator(models)
        assert torch.allclose(models.generator(rgb, part)[0], teacher, rtol=1e-6, atol=0)
    w = models.generator.decoder.up1[-1].conv.weight
    n = models.teacher.decoder.up1[-1].conv.weight.shape[1]
    assert w.shape[1] == n + 2 * cfg.model.stem_channels and not w[:, n:].any()
    loss, _, _ = generator_losses(models, batch, cfg)
    loss.backward()
    assert w.grad[:, n:].abs().sum() > 0  # the zero weights are trained from the first step


def test_a_teacher_with_the_full_res_skip_hands_it_to_the_generator():
    torch.manual_seed(0)
    cfg = micro_config(
        model={"dropout": 0.0, "generator_full_res_skip": True, "teacher_full_res_skip": True}
    )
    models, batch = LeadModels(cfg), _batch(cfg)
    rgb, part = batch.frames[:, 1], batch.partial
    w = models.teacher.decoder.up1[-1].conv.weight
    n = models.generator.decoder.up1[-1].conv.weight.shape[1]
    assert w.shape[1] == n  # the teacher's last stage takes the full-res features too
    skip = slice(n - 2 * cfg.model.stem_channels, n)  # the full-res features' input channels
    loss, _ = teacher_losses(models, batch, cfg)
    loss.backward()
    assert w.grad[:, skip].abs().sum() > 0
    with torch.no_grad():
        w[:, skip] += 0.1  # skip weights the generator must inherit
        models.eval()
        start_generator(models)
        teacher = models.teacher(rgb, part)[0]
        assert torch.allclose(models.generator(rgb, part)[0], teacher, rtol=1e-6, atol=0)
    with pytest.raises(ModelError, match="needs generator_full_res_skip"):
        micro_config(model={"teacher_full_res_skip": True, "generator_full_res_skip": False})


def test_train_writes_checkpoints_that_load_with_weights_only(tmp_path):
    cfg = micro_config(teacher_steps=2, generator_steps=2)
    seen = []
    final = train(cfg, SynthSource([0], frames=2), tmp_path, callback=seen.append)
    assert final == tmp_path / "model.pt"
    assert [p.step for p in seen] == [1, 2, 3, 4]
    assert [p.phase for p in seen] == ["teacher", "teacher", "generator", "generator"]
    state = torch.load(final, weights_only=True)
    assert state["step"] == 4 and state["config"] == cfg.model_dump(mode="json")
    assert set(state["models"]) == {"teacher", "pose", "generator"}
    ckpt = load_state(latest_checkpoint(tmp_path))
    assert ckpt["step"] == 4 and "optimisers" in ckpt and "rng" in ckpt
    assert len(list((tmp_path / "checkpoints").glob("step_*.pt"))) == cfg.keep_checkpoints
    assert (tmp_path / "config.json").exists() and (tmp_path / "losses.jsonl").exists()
    with pytest.raises(ModelError, match="already holds checkpoints"):
        train(cfg, SynthSource([0], frames=2), tmp_path)


def test_load_state_rejects_foreign_and_corrupt_files(tmp_path):
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="expected a lead checkpoint"):
        load_state(tmp_path / "other.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="not a loadable checkpoint"):
        load_state(tmp_path / "bad.pt")


def test_stop_and_resume_in_process_equals_one_run(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=3)
    one = train(cfg, SynthSource([0], frames=2), tmp_path / "one")
    train(cfg, SynthSource([0], frames=2), tmp_path / "two", stop_after=4)
    two = train(cfg, SynthSource([0], frames=2), tmp_path / "two", resume=True)
    _assert_same_weights(one, two)
    with pytest.raises(ModelError, match=r"different config: optim.generator_steps \(3 there"):
        train(
            micro_config(teacher_steps=3, generator_steps=4),
            SynthSource([0], frames=2),
            tmp_path / "two",
            resume=True,
        )


def test_a_killed_run_resumes_on_another_machine_setting(tmp_path):
    """The machine's settings (threads, loader, logging cadence) may change on resume; the steps
    are the same, so the run ends with the weights of one uninterrupted run."""
    cfg = micro_config(teacher_steps=3, generator_steps=3)
    one = train(cfg, SynthSource([0], frames=2), tmp_path / "one")
    train(cfg, SynthSource([0], frames=2), tmp_path / "two", stop_after=4)
    moved = micro_config(teacher_steps=3, generator_steps=3, log_every=2, checkpoint_every=3)
    two = train(moved, SynthSource([0], frames=2), tmp_path / "two", resume=True)
    _assert_same_weights(one, two)
    saved = json.loads((tmp_path / "two" / "config.json").read_text())
    assert (saved["log_every"], saved["checkpoint_every"]) == (2, 3)


def test_a_run_saved_before_a_setting_existed_resumes_at_its_default(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=0)
    train(cfg, SynthSource([0], frames=2), tmp_path / "run", stop_after=2)
    ck = latest_checkpoint(tmp_path / "run")
    state = torch.load(ck, weights_only=True)
    del state["config"]["loss"]["w_travel"]  # a checkpoint from before loss.w_travel
    torch.save(state, ck)
    assert train(cfg, SynthSource([0], frames=2), tmp_path / "run", resume=True).exists()


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(v, b[k]) for k, v in a.items())


def test_a_run_from_an_earlier_teacher_trains_only_the_generator(tmp_path):
    src_cfg = micro_config(teacher_steps=2, generator_steps=2)
    src = train(src_cfg, SynthSource([0], frames=2), tmp_path / "src")
    # Generator-phase settings may change (here its loss weights, length and dropout).
    cfg = micro_config(
        teacher_steps=2, generator_steps=3, model={"dropout": 0.1}, loss={"w_gan": 0.2}
    )
    seen = []
    out = train(
        cfg, SynthSource([0], frames=2), tmp_path / "gen", callback=seen.append, teacher_from=src
    )
    assert [(p.phase, p.step) for p in seen] == [("generator", k) for k in (3, 4, 5)]
    a, b = torch.load(src, weights_only=True), torch.load(out, weights_only=True)
    assert _same(a["models"]["teacher"], b["models"]["teacher"])
    assert _same(a["models"]["pose"], b["models"]["pose"])
    assert not _same(b["models"]["generator"], b["models"]["teacher"])  # it was trained
    assert b["config"] == cfg.model_dump(mode="json")
    record = json.loads((tmp_path / "gen" / "teacher.json").read_text())
    assert record == {"source": str(src.resolve()), "step": 4}


def test_generator_phase_keys_are_config_keys_the_teacher_phase_does_not_read():
    from model.config import TrainConfig
    from model.train import GENERATOR_PHASE_KEYS, _flat

    keys = set(_flat(TrainConfig().model_dump(mode="json")))
    assert keys >= GENERATOR_PHASE_KEYS, GENERATOR_PHASE_KEYS - keys
    teacher_phase = {"seed", "optim.lr", "optim.teacher_steps", "loss.w_part", "model.scales"}
    assert not GENERATOR_PHASE_KEYS & teacher_phase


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


def test_a_run_from_a_teacher_killed_before_its_first_checkpoint_restarts_from_it(tmp_path):
    cfg = micro_config(teacher_steps=2, generator_steps=2)
    src = train(cfg, SynthSource([0], frames=2), tmp_path / "src")
    run = tmp_path / "gen"
    run.mkdir()
    (run / "teacher.json").write_text(json.dumps({"source": str(src), "step": 4}))
    seen = []
    out = train(cfg, SynthSource([0], frames=2), run, resume=True, callback=seen.append)
    assert [p.step for p in seen] == [3, 4]
    a, b = torch.load(src, weights_only=True), torch.load(out, weights_only=True)
    assert _same(a["models"]["teacher"], b["models"]["teacher"])


def _assert_same_weights(a: Path, b: Path) -> None:
    sa, sb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    assert sa["step"] == sb["step"]
    for net in ("teacher", "pose", "generator"):
        for k, v in sa["models"][net].items():
            assert torch.equal(v, sb["models"][net][k]), f"{net}.{k} differs"


def test_resume_after_a_kill_continues_exactly(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "tests.model.helpers", str(tmp_path / "killed")]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 120
    try:
        while latest_checkpoint(tmp_path / "killed") is None:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (tmp_path / "killed" / "model.pt").exists(), "the run ended before it was killed"
    saved = load_state(latest_checkpoint(tmp_path / "killed"))["step"]
    assert 2 <= saved < 10
    done = subprocess.run([*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()
    from model.train import train as train_fn
    from tests.model.helpers import micro_config as mc

    train_fn(
        mc(teacher_steps=6, generator_steps=4), SynthSource([0, 1], frames=3), tmp_path / "straight"
    )
    _assert_same_weights(tmp_path / "killed" / "model.pt", tmp_path / "straight" / "model.pt")


def test_torchrun_two_processes_on_cpu(tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip(f"no torchrun beside {sys.executable}")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [
        str(torchrun),
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "tests.model.helpers",
        str(tmp_path),
        "--ddp",
    ]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    state = torch.load(tmp_path / "model.pt", weights_only=True)
    assert state["step"] == 4
    # Rank 0 alone writes: one log line per step, not two.
    assert len((tmp_path / "losses.jsonl").read_text().splitlines()) == 4


def test_automask_only_lowers_the_photometric_term():
    torch.manual_seed(0)
    cfg = micro_config()
    models, batch = LeadModels(cfg), _batch(cfg)
    with torch.no_grad():
        torch.manual_seed(1)  # the same random input crop (loss.part_input_keep) in both calls
        _, masked = teacher_losses(models, batch, cfg, automask=True)
        torch.manual_seed(1)
        _, plain = teacher_losses(models, batch, cfg, automask=False)
    assert masked["photo"] <= plain["photo"] + 1e-4
    assert masked["partial"] == pytest.approx(plain["partial"])
