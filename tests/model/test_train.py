"""Training: losses fall when overfitting one batch, checkpoints load with weights_only=True,
and a run killed after a checkpoint resumes to exactly the uninterrupted result."""

from __future__ import annotations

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
from model.train import (
    LeadModels,
    discriminator_losses,
    generator_losses,
    latest_checkpoint,
    load_state,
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


def test_generator_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    cfg = micro_config(model={"dropout": 0.05})
    models, batch = LeadModels(cfg), _batch(cfg)
    models.teacher.eval()
    models.pose.eval()
    models.generator.load_state_dict(models.teacher.state_dict())
    g_opt = torch.optim.Adam(models.generator.parameters(), lr=2e-3)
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
    with pytest.raises(ModelError, match="different config"):
        train(
            micro_config(teacher_steps=3, generator_steps=4),
            SynthSource([0], frames=2),
            tmp_path / "two",
            resume=True,
        )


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
        _, masked = teacher_losses(models, batch, cfg, automask=True)
        _, plain = teacher_losses(models, batch, cfg, automask=False)
    assert masked["photo"] <= plain["photo"] + 1e-4
    assert masked["partial"] == pytest.approx(plain["partial"])
