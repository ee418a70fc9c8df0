"""Checkpoints: writing and reading them, a run's start from one (resume, or an earlier run's
teacher), and the config comparisons that guard both.

A training checkpoint `RUN/checkpoints/step_NNNNNNN.pt` holds all weights, the optimiser states,
the step, torch's RNG states and the resolved config, so a killed run resumes exactly where its
last checkpoint left off. `RUN/model.pt` holds the weights of teacher, pose network and generator
and the config, for `lead-eval` and `model.inference.load_checkpoint`. Both load with
weights_only=True, and a stored config written by an earlier version is migrated to this
version's layout (`model.config.migrate_stored_config`) before it is validated.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.config import (
    GENERATOR_PHASE_KEYS,
    RESUME_FREE_KEYS,
    TrainConfig,
    migrate_stored_config,
)
from model.errors import ModelError
from model.networks import LeadModels
from model.optimisers import Optimisers
from rig.files import atomic_write
from rig.settings import validate

CHECKPOINT_FORMAT = 1


def checkpoint_dir(out_dir: Path | str) -> Path:
    return Path(out_dir) / "checkpoints"


def latest_checkpoint(out_dir: Path | str) -> Path | None:
    """The highest-step complete checkpoint (temporary files of an interrupted write are ignored)."""
    found = sorted(checkpoint_dir(out_dir).glob("step_*.pt"))
    return found[-1] if found else None


def save_atomic(obj: dict[str, Any], path: Path) -> None:
    """torch.save to a temporary name in the same folder, then rename: never a partial file."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write(path, buf.getvalue())


def load_state(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """A checkpoint dict, loaded with weights_only=True (tensors and plain containers only)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # torch raises a bare RuntimeError/UnpicklingError on bad files
        raise ModelError(
            f"{path}: not a loadable checkpoint ({type(err).__name__}: {err})"
        ) from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(
            f"{path}: expected a lead checkpoint of format {CHECKPOINT_FORMAT}, got {type(state).__name__} without it"
        )
    need = {"config": dict, "models": dict, "step": int}
    if state.get("kind") == "training":
        need.update(optimisers=dict, rng=dict)
    bad = [k for k, kind in need.items() if not isinstance(state.get(k), kind)]
    if bad:
        raise ModelError(f"{path}: a damaged checkpoint: no valid {', '.join(bad)}")
    return state


def load_weights(module: nn.Module, weights: Any, source: str) -> None:
    """Load a state dict into `module` once it is checked against the module's own: the same
    keys, the same shapes, finite values (ModelError naming what differs, on one line), so a
    checkpoint whose weights do not fit its config is refused before any is copied."""
    if weights is None:
        raise ModelError(f"{source}: no weights stored")
    if not isinstance(weights, dict) or not all(
        isinstance(v, torch.Tensor) for v in weights.values()
    ):
        raise ModelError(f"{source}: expected a mapping of tensors, got {type(weights).__name__}")
    expected = module.state_dict()
    missing = [k for k in expected if k not in weights]
    unexpected = [k for k in weights if k not in expected]
    shapes = [
        f"{k}: {list(weights[k].shape)} stored, {list(v.shape)} expected"
        for k, v in expected.items()
        if k in weights and weights[k].shape != v.shape
    ]
    non_finite = [
        k for k, v in weights.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    problems = [
        f"{len(found)} {what} (first {found[0]})"
        for what, found in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("of another shape", shapes),
            ("not finite", non_finite),
        )
        if found
    ]
    if problems:
        raise ModelError(f"{source}: its weights do not fit its config: {'; '.join(problems)}")
    module.load_state_dict(weights)


def read_run_json(path: Path) -> dict[str, Any]:
    """A JSON file a run wrote (config.json, teacher.json) as a mapping; ModelError naming it
    when it is not one (a damaged or hand-edited file)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ModelError(f"{path}: not readable JSON ({' '.join(str(err).split())})") from None
    if not isinstance(data, dict):
        raise ModelError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def stored_config(data: Any, source: str) -> TrainConfig:
    """A config as stored in a checkpoint or a run's config.json, in this version's layout and
    validated (ModelError naming `source` when it is not valid)."""
    return validate(TrainConfig, migrate_stored_config(data, source), source, ModelError)


def model_state(models: LeadModels, cfg: TrainConfig, step: int) -> dict[str, Any]:
    """The inference checkpoint: weights of teacher, pose and generator, and the config."""
    return {
        "format": CHECKPOINT_FORMAT,
        "kind": "model",
        "config": cfg.model_dump(mode="json"),
        "step": step,
        "models": {k: getattr(models, k).state_dict() for k in ("teacher", "pose", "generator")},
    }


def _rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, torch.Tensor], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def save_checkpoint(
    out_dir: Path,
    models: LeadModels,
    opts: Optimisers,
    cfg: TrainConfig,
    step: int,
    device: torch.device,
) -> None:
    """The training checkpoint of `step`; only the newest `cfg.keep_checkpoints` are kept."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "kind": "training",
        "config": cfg.model_dump(mode="json"),
        "step": step,
        "models": models.state_dict(),
        "optimisers": opts.state_dict(),
        "rng": _rng_state(device),
    }
    save_atomic(state, checkpoint_dir(out_dir) / f"step_{step:07d}.pt")
    for old in sorted(checkpoint_dir(out_dir).glob("step_*.pt"))[: -cfg.keep_checkpoints]:
        old.unlink()


def flat_keys(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config dump -> {dotted key: value}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(ours: dict[str, Any], theirs: dict[str, Any], free: frozenset[str]) -> list[str]:
    """The dotted keys outside `free` where two config dumps (`model_dump(mode="json")`)
    differ, sorted, each as "key (theirs there, ours here)"."""
    a, b = flat_keys(ours), flat_keys(theirs)
    keys = sorted(k for k in a.keys() | b.keys() if k not in free and a.get(k) != b.get(k))
    return [f"{k} ({b.get(k)!r} there, {a.get(k)!r} here)" for k in keys]


def describe_changes(changes: list[str]) -> str:
    """The first four of `config_changes`, and how many more."""
    more = f" and {len(changes) - 4} more" if len(changes) > 4 else ""
    return ", ".join(changes[:4]) + more


def config_differences(ours: TrainConfig, theirs: TrainConfig, free: frozenset[str]) -> str:
    """The settings outside `free` in which two configs differ, described for a message
    (`describe_changes`); "" when they agree."""
    differ = config_changes(ours.model_dump(mode="json"), theirs.model_dump(mode="json"), free)
    return describe_changes(differ) if differ else ""


def load_teacher(
    path: Path | str, cfg: TrainConfig, device: torch.device | str = "cpu"
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], int]:
    """The teacher and pose network weights of a finished teacher phase, for a run with `cfg`.

    path: an earlier run's model.pt or a training checkpoint at or after its teacher phase.
    Returns (teacher state dict, pose state dict, the checkpoint's step). Raises ModelError when
    the checkpoint's teacher phase is unfinished, or when its config differs from `cfg` in
    anything but `GENERATOR_PHASE_KEYS` (the keys are named).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such checkpoint (expected an earlier run's model.pt)")
    state = load_state(path, device)
    src = stored_config(state.get("config"), f"{path}: its config is not valid")
    differ = config_differences(cfg, src, GENERATOR_PHASE_KEYS)
    if differ:
        raise ModelError(
            f"{path}: its teacher was trained with other settings: {differ}; "
            "only the generator phase's settings may change"
        )
    step, t_steps = int(state.get("step", -1)), src.optim.teacher_steps
    if step < t_steps:
        raise ModelError(f"{path}: its teacher phase is unfinished (step {step} of {t_steps})")
    models = state.get("models")
    models = models if isinstance(models, dict) else {}
    if state.get("kind") == "model":
        teacher, pose = models.get("teacher"), models.get("pose")
    else:
        teacher = {k[len("teacher.") :]: v for k, v in models.items() if k.startswith("teacher.")}
        pose = {k[len("pose.") :]: v for k, v in models.items() if k.startswith("pose.")}
    if not teacher or not pose:
        raise ModelError(f"{path}: holds no teacher and pose network weights")
    return teacher, pose, step


def resume_checkpoint(
    path: Path, models: LeadModels, opts: Optimisers, cfg: TrainConfig, device: torch.device
) -> int:
    """Load a training checkpoint into `models`, `opts` and torch's RNGs; returns its step.
    Its config must equal `cfg` but for `RESUME_FREE_KEYS` (ModelError naming the keys)."""
    state = load_state(path, device)
    # Validated first, so a run saved before a setting existed resumes at its default.
    try:
        saved = TrainConfig.model_validate(migrate_stored_config(state["config"], str(path)))
    except ValueError:
        raise ModelError(
            f"{path}: saved with a config this version does not read; resume with the "
            "version that wrote it"
        ) from None
    differ = config_differences(cfg, saved, RESUME_FREE_KEYS)
    if differ:
        raise ModelError(
            f"{path}: saved with a different config: {differ}; resume "
            "with the run's own config.json (only the machine's settings may change: "
            f"{', '.join(sorted(RESUME_FREE_KEYS))})"
        )
    load_weights(models, state["models"], str(path))
    try:
        opts.load_state_dict(state["optimisers"])
        _set_rng_state(state["rng"], device)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        msg = " ".join(str(err).split())[:200]
        raise ModelError(f"{path}: its optimiser or RNG state does not fit ({msg})") from None
    return int(state["step"])


@dataclass(frozen=True)
class RunStart:
    """Where a run starts: the global step, and the teacher this call took from an earlier run
    (`teacher.json`'s record: {"source": path, "step": its step}) or None."""

    step: int
    teacher_record: dict[str, Any] | None


def start_run(
    out_dir: Path,
    models: LeadModels,
    opts: Optimisers,
    cfg: TrainConfig,
    device: torch.device,
    resume: bool,
    teacher_from: Path | str | None,
) -> RunStart:
    """Load what a run starts from into `models` and `opts`: its latest checkpoint (`resume`),
    or the teacher and pose network of `teacher_from` (a run killed before its first checkpoint
    takes the teacher its teacher.json names), or nothing (step 0). A folder that holds
    checkpoints without `resume` is a ModelError: nothing is overwritten."""
    latest = latest_checkpoint(out_dir)
    if latest is not None and not resume:
        raise ModelError(
            f"{out_dir} already holds checkpoints ({latest.name}); resume it or pick a new folder"
        )
    if latest is not None:
        return RunStart(resume_checkpoint(latest, models, opts, cfg, device), None)
    recorded = out_dir / "teacher.json"
    if teacher_from is None and resume and recorded.is_file():
        # Killed before its first checkpoint: start again from the same teacher.
        teacher_from = read_run_json(recorded).get("source")
        if not isinstance(teacher_from, str):
            raise ModelError(f"{recorded}: expected the teacher's checkpoint as 'source'")
    if teacher_from is None:
        return RunStart(0, None)
    teacher, pose, src_step = load_teacher(teacher_from, cfg, device)
    load_weights(models.teacher, teacher, f"{teacher_from}: teacher")
    load_weights(models.pose, pose, f"{teacher_from}: pose network")
    record = {"source": str(Path(teacher_from).resolve()), "step": src_step}
    return RunStart(cfg.optim.teacher_steps, record)
