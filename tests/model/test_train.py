"""The training loop: it writes checkpoints that load with weights_only=True, a run stopped or
killed after a checkpoint resumes to exactly the uninterrupted result, a run on an earlier run's
teacher trains only the generator, and torchrun's processes train one model."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from model.checkpoints import latest_checkpoint, load_state
from model.errors import ModelError
from model.train import train
from tests.model.helpers import micro_config, same_weights
from tests.model.synthetic import SynthSource

ROOT = Path(__file__).resolve().parents[2]


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(v, b[k]) for k, v in a.items())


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


def test_stop_and_resume_in_process_equals_one_run(tmp_path):
    cfg = micro_config(teacher_steps=3, generator_steps=3)
    one = train(cfg, SynthSource([0], frames=2), tmp_path / "one")
    train(cfg, SynthSource([0], frames=2), tmp_path / "two", stop_after=4)
    # As if killed after logging steps 3 and 4 but before checkpointing step 4: the resumed
    # run does them again, and its loss log holds each step once, as one run's does.
    (tmp_path / "two" / "checkpoints" / "step_0000004.pt").unlink()
    assert load_state(latest_checkpoint(tmp_path / "two"))["step"] == 2
    two = train(cfg, SynthSource([0], frames=2), tmp_path / "two", resume=True)
    same_weights(one, two)
    logged = (tmp_path / "two" / "losses.jsonl").read_text()
    assert [json.loads(line)["step"] for line in logged.splitlines()] == [1, 2, 3, 4, 5, 6]
    assert logged == (tmp_path / "one" / "losses.jsonl").read_text()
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
    same_weights(one, two)
    saved = json.loads((tmp_path / "two" / "config.json").read_text())
    assert (saved["log_every"], saved["checkpoint_every"]) == (2, 3)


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
    train(
        micro_config(teacher_steps=6, generator_steps=4),
        SynthSource([0, 1], frames=3),
        tmp_path / "straight",
    )
    same_weights(tmp_path / "killed" / "model.pt", tmp_path / "straight" / "model.pt")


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
