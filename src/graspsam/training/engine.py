"""``train(config)``: the Lightning Trainer set up for GraspSAM and the baselines.

* Strategies come from Lightning (``trainer.strategy=ddp``, ``devices``, ``num_nodes``): multi-GPU and
  multi-node without a home-made loop.
* Checkpoints are folders, never pickles: ``model.safetensors`` (trainable weights and buffers),
  ``state.safetensors`` + ``state.json`` (optimiser, scheduler, loop progress, sampler position, RNG)
  and ``config.yaml``. Written to a temporary folder and renamed, so a kill never leaves half a
  checkpoint.
* ``trainer.resume=auto`` picks the run folder's ``last.ckpt``: a killed run continues at the same
  step with the same optimiser state and the same remaining batches.
* The best checkpoint is chosen on the validation split (``trainer.monitor``), which the data layer
  carves out of the training (Base) set; the test splits are never seen during training.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment
from lightning.pytorch.plugins.io import CheckpointIO
from lightning.pytorch.utilities import rank_zero_warn

from graspsam.training.config import TrainConfig, bf16_cpu_warning, save_config
from graspsam.training.datamodule import GraspDataModule
from graspsam.training.module import CheckpointError, GraspModule
from graspsam.utils import cpu_memory

_TENSOR = "__tensor__"
_ITEMS = "__items__"
_TUPLE = "__tuple__"


def _encode(obj: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    """A checkpoint dict -> JSON tree; tensors go to ``tensors`` and are referenced by name."""
    if isinstance(obj, torch.Tensor):
        name = f"t{len(tensors)}"
        tensors[name] = obj.detach().cpu().contiguous().clone()
        return {_TENSOR: name}
    if isinstance(obj, np.ndarray):
        return _encode(torch.from_numpy(np.ascontiguousarray(obj)), tensors, where)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            return {k: _encode(v, tensors, f"{where}.{k}") for k, v in obj.items()}
        # Optimiser state is keyed by int parameter ids: keep the keys' types.
        return {
            _ITEMS: [
                [_encode(k, tensors, where), _encode(v, tensors, f"{where}.{k}")] for k, v in obj.items()
            ]
        }
    if isinstance(obj, tuple):
        return {_TUPLE: [_encode(v, tensors, where) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, tensors, where) for v in obj]
    raise CheckpointError(f"cannot store {type(obj).__name__} at checkpoint key {where!r} without pickling")


def _decode(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, dict):
        if _TENSOR in obj and len(obj) == 1:
            return tensors[obj[_TENSOR]]
        if _ITEMS in obj and len(obj) == 1:
            return {_hashable(_decode(k, tensors)): _decode(v, tensors) for k, v in obj[_ITEMS]}
        if _TUPLE in obj and len(obj) == 1:
            return tuple(_decode(v, tensors) for v in obj[_TUPLE])
        return {k: _decode(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, tensors) for v in obj]
    return obj


def _hashable(key: Any) -> Any:
    return tuple(key) if isinstance(key, list) else key


class SafetensorsCheckpointIO(CheckpointIO):
    """Lightning checkpoints as a folder of safetensors + JSON (loading never runs pickled code)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        from safetensors.torch import save_file

        model = {
            k: v.detach().cpu().contiguous().clone() for k, v in checkpoint.get("state_dict", {}).items()
        }
        rest = {k: v for k, v in checkpoint.items() if k != "state_dict"}
        tensors: dict[str, torch.Tensor] = {}
        tree = _encode(rest, tensors, "checkpoint")
        save_file(model, str(tmp / "model.safetensors"))
        save_file(tensors, str(tmp / "state.safetensors"))
        (tmp / "state.json").write_text(json.dumps(tree))
        config = checkpoint.get("graspsam_config")
        if config is not None:
            save_config(TrainConfig.from_dict(_lists_to_tuples(config)), tmp / "config.yaml")
        if path.exists():
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        tmp.rename(path)

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict:
        return load_training_checkpoint(path, map_location)

    def remove_checkpoint(self, path: Any) -> None:
        path = Path(path)
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _lists_to_tuples(config: dict[str, Any]) -> dict[str, Any]:
    config = json.loads(json.dumps(config))
    config["optim"]["betas"] = tuple(config["optim"]["betas"])
    return config


def load_training_checkpoint(path: str | Path, map_location: Any = None) -> dict[str, Any]:
    """A training checkpoint folder back into Lightning's dict (``state_dict`` etc.)."""
    from safetensors.torch import load_file

    path = Path(path)
    files = [path / "model.safetensors", path / "state.safetensors", path / "state.json"]
    missing = [f.name for f in files if not f.exists()]
    if missing:
        raise CheckpointError(f"{path} is not a graspsam training checkpoint (missing {', '.join(missing)})")
    device = "cpu" if map_location is None or callable(map_location) else str(map_location)
    tensors = load_file(str(path / "state.safetensors"), device=device)
    checkpoint = _decode(json.loads((path / "state.json").read_text()), tensors)
    checkpoint["state_dict"] = load_file(str(path / "model.safetensors"), device=device)
    return checkpoint


def is_training_checkpoint(path: str | Path) -> bool:
    path = Path(path)
    return (path / "state.json").is_file() and (path / "model.safetensors").is_file()


class _ConsumedBatches(Callback):
    """Counts trained batches on the sampler the fit loop really iterates (Lightning may build more
    than one train loader, e.g. to estimate the number of steps), before this batch's checkpoint."""

    def on_train_batch_start(
        self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        from graspsam.training.datamodule import ResumableDataLoader

        loaders = trainer.train_dataloader
        for loader in loaders if isinstance(loaders, (list, tuple)) else [loaders]:
            if isinstance(loader, ResumableDataLoader):
                loader.sampler.consumed_batches += 1


class _ExportBest(Callback):
    """After fit, write the best checkpoint's weights as an inference checkpoint (``export/``)."""

    def __init__(self, checkpoints: Checkpoints, out: Path) -> None:
        self.checkpoints, self.out = checkpoints, out

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_rank != 0 or not exportable(pl_module.model):
            return
        best = self.checkpoints.best_path or self.checkpoints.last_path
        if best:
            export_checkpoint(best, self.out, model=pl_module.model)


def exportable(model: torch.nn.Module) -> bool:
    from graspsam.modeling.baselines import BaselineGraspModel

    if isinstance(model, BaselineGraspModel):
        return True
    from graspsam.modeling.graspsam import GraspSAM

    return isinstance(model, GraspSAM)


def export_checkpoint(
    training_checkpoint: str | Path, out: str | Path, model: torch.nn.Module | None = None
) -> Path:
    """A training checkpoint -> an inference folder ``config.json`` + ``model.safetensors``.

    GraspSAM runs go through ``save_graspsam`` (the model package's format, which
    ``graspsam eval --model`` loads); baselines write the same two files with ``arch`` in the config.
    ``model``: the (already built) network to load the weights into; rebuilt from the config if None.
    """
    from safetensors.torch import save_file

    from graspsam.training.module import build_model

    ckpt = load_training_checkpoint(training_checkpoint)
    config = TrainConfig.from_dict(_lists_to_tuples(ckpt["graspsam_config"]))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = {k.removeprefix("model."): v.contiguous() for k, v in ckpt["state_dict"].items()}
    if model is None:
        model = build_model(config.model)
    result = model.load_state_dict(state, strict=False)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    if result.unexpected_keys or trainable & set(result.missing_keys):
        raise CheckpointError(
            f"{training_checkpoint} does not fit {config.model.arch}: "
            f"unexpected {result.unexpected_keys[:5]}, missing "
            f"{sorted(trainable & set(result.missing_keys))[:5]}"
        )
    meta = {
        "epoch": ckpt.get("epoch"),
        "global_step": ckpt.get("global_step"),
        "trained_from": str(training_checkpoint),
    }
    if config.model.arch == "graspsam":
        from graspsam.modeling.serialization import save_graspsam

        # Started from a saved model's weights (model.init_weights): its frozen SAM is in no file of
        # its own, so the export carries it.
        save_graspsam(model, out, self_contained=bool(config.model.init_weights), extra={"training": meta})
    else:
        save_file(
            {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()},
            str(out / "model.safetensors"),
        )
        header = {
            "format": BASELINE_FORMAT,
            "arch": config.model.arch,
            "model": dataclasses.asdict(config.model),
            **meta,
        }
        (out / "config.json").write_text(json.dumps(header, indent=2))
    return out


BASELINE_FORMAT = "graspsam-baseline"


@dataclass
class TrainResult:
    run_dir: Path
    best_checkpoint: str | None
    last_checkpoint: str | None
    global_step: int
    epoch: int
    metrics: dict[str, float]


def _resume_path(config: TrainConfig, ckpt_dir: Path) -> str | None:
    r = config.trainer.resume
    if r is None or r in ("", "none", "null", "false"):
        return None
    if r == "auto":
        last = ckpt_dir / "last.ckpt"
        return str(last) if is_training_checkpoint(last) else None
    if not is_training_checkpoint(r):
        raise CheckpointError(f"trainer.resume={r!r} is not a training checkpoint folder")
    return r


class _ResumedExperimentWriter(ExperimentWriter):
    """Lightning's CSV writer deletes ``metrics.csv`` when the folder is reused. On a resume this one
    keeps the rows the killed run logged before its checkpoint's step (the rows after it belong to
    steps the resumed run trains again) and appends to them."""

    def __init__(self, log_dir: str, resume_step: int) -> None:
        self._resume_step = resume_step
        super().__init__(log_dir)

    def _check_log_dir_exists(self) -> None:
        path = Path(self.metrics_file_path)
        if not path.is_file():
            return
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            keys = list(reader.fieldnames or [])
            rows = [r for r in reader if r.get("step") and int(float(r["step"])) < self._resume_step]
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
        self.metrics_keys = sorted(keys)


class _ResumedCSVLogger(CSVLogger):
    def __init__(self, save_dir: str, resume_step: int) -> None:
        super().__init__(save_dir, name="logs", version="")
        self._resume_step = resume_step

    @property
    @rank_zero_experiment  # as Lightning's: only rank 0 may touch the file under DDP
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _ResumedExperimentWriter(self.log_dir, self._resume_step)
        return self._experiment


def _runs_on_cpu(accelerator: str) -> bool:
    return accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available()
                                    and not torch.backends.mps.is_available())


class _LastCheckpoint(ModelCheckpoint):
    """``last.ckpt`` every ``every_n_train_steps`` and at each training epoch's end.

    Lightning's own callback does not write at the epoch's end once ``every_n_train_steps`` is set;
    and a checkpoint written on an epoch's last batch, before that epoch's validation and end-of-epoch
    hooks, does not resume exactly: Lightning marks that epoch finished without running them (and its
    data loader then serves the next epoch one batch too many). So the last batch's checkpoint is
    the epoch-end one, written after validation.
    """

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any,
                           **kwargs: Any) -> None:
        if trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
            return
        super().on_train_batch_end(trainer, pl_module, *args, **kwargs)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))


@dataclass
class Checkpoints:
    """The run's two checkpoint callbacks. ``best`` keeps the best checkpoint by ``trainer.monitor``,
    saved when validation produces it; ``last`` is ``last.ckpt``, written every
    ``trainer.checkpoint_every_n_steps`` and at each epoch's end whatever the monitored metric, so a
    run killed before its first validation still resumes where it was."""

    best: ModelCheckpoint
    last: ModelCheckpoint

    @property
    def best_path(self) -> str | None:
        return self.best.best_model_path or None

    @property
    def last_path(self) -> str | None:
        return self.last.last_model_path or None


def build_trainer(
    config: TrainConfig, run_dir: Path, callbacks: list[Callback] | None = None, **overrides: Any
) -> tuple[L.Trainer, Checkpoints]:
    t = config.trainer
    ckpt_dir = run_dir / "checkpoints"
    monitor = t.monitor if config.data.val_split else None
    best = ModelCheckpoint(
        dirpath=ckpt_dir,
        filename="best-{epoch:03d}-{step:06d}",
        monitor=monitor,
        mode="max" if monitor and "success" in monitor else "min",
        save_top_k=1,
        save_last=False,
        save_on_train_epoch_end=monitor is None,
        # A run killed after writing best-E-S.ckpt but before its next last.ckpt trains step S again
        # and writes the same checkpoint: it replaces the file rather than adding best-E-S-v1.ckpt.
        enable_version_counter=False,
    )
    last = _LastCheckpoint(
        dirpath=ckpt_dir,
        monitor=None,
        save_top_k=0,
        save_last=True,
        every_n_train_steps=t.checkpoint_every_n_steps or None,
        save_on_train_epoch_end=True,
        # One last.ckpt per run: a resumed run whose callback state was not restored (another
        # checkpoint frequency, an older engine) must overwrite it, not write last-v1.ckpt beside a
        # stale last.ckpt that the next resume would pick.
        enable_version_counter=False,
    )
    checkpoints = Checkpoints(best, last)
    loggers: list[Any] = []
    if "csv" in t.loggers:
        resume = _resume_path(config, ckpt_dir)
        if resume is None:
            loggers.append(CSVLogger(str(run_dir), name="logs", version=""))
        else:
            step = int(json.loads((Path(resume) / "state.json").read_text())["global_step"])
            loggers.append(_ResumedCSVLogger(str(run_dir), step))
    if "tensorboard" in t.loggers:
        loggers.append(L.pytorch.loggers.TensorBoardLogger(str(run_dir), name="tensorboard", version=""))
    all_callbacks = [_ConsumedBatches(), best, last, _ExportBest(checkpoints, run_dir / "export"),
                     *(callbacks or [])]
    slow = bf16_cpu_warning(str(t.precision), t.accelerator)
    if slow:
        rank_zero_warn(slow)
    kwargs: dict[str, Any] = dict(
        max_epochs=t.epochs,
        max_steps=t.max_steps,
        max_time={"minutes": t.max_minutes} if t.max_minutes else None,
        precision=str(t.precision),
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=t.strategy,
        default_root_dir=str(run_dir),
        logger=loggers or False,
        callbacks=all_callbacks,
        enable_progress_bar=t.progress_bar,
        log_every_n_steps=t.log_every_n_steps,
        check_val_every_n_epoch=t.val_every_n_epochs,
        plugins=[SafetensorsCheckpointIO()],
        use_distributed_sampler=False,
        deterministic=t.deterministic,
        num_sanity_val_steps=0,
        enable_model_summary=False,
    )
    kwargs.update(overrides)
    return L.Trainer(**kwargs), checkpoints


def train(
    config: TrainConfig,
    *,
    model: torch.nn.Module | None = None,
    datamodule: L.LightningDataModule | None = None,
    callbacks: list[Callback] | None = None,
    **trainer_overrides: Any,
) -> TrainResult:
    """Train (or resume) the run ``config`` describes; returns where everything went.

    ``model`` / ``datamodule`` replace the ones the config would build (tests, custom data).
    """
    config.validate()
    if config.trainer.reuse_cpu_memory and _runs_on_cpu(config.trainer.accelerator):

        if not cpu_memory.reuse_freed_memory():
            rank_zero_warn("trainer.reuse_cpu_memory needs glibc (Linux); keeping the system allocator's "
                           "defaults")
    L.seed_everything(config.trainer.seed, workers=True, verbose=False)
    run_dir = Path(config.trainer.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, run_dir / "config.yaml")
    module = GraspModule(config, model=model)
    datamodule = datamodule or GraspDataModule(config, model=module.model)
    trainer, checkpoints = build_trainer(config, run_dir, callbacks, **trainer_overrides)
    ckpt_path = _resume_path(config, run_dir / "checkpoints")
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.as_tensor(v).numel() == 1}
    return TrainResult(
        run_dir,
        checkpoints.best_path,
        checkpoints.last_path,
        int(trainer.global_step),
        int(trainer.current_epoch),
        metrics,
    )
