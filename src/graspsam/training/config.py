"""Training configuration: nested dataclasses, YAML files and ``key=value`` overrides.

The defaults are the paper's recipe (GraspSAM, ICRA 2025, "Training Details"): EfficientSAM ViT-t + Rein,
10 positive points from the ground-truth mask, batch 8, 50 epochs, AdamW at lr 1e-5 with cosine
annealing, no augmentation, loss = 2 * L_mask + 1 * L_grasp (foreground 1, background 0.01).

Overrides use dotted keys (``optim.lr=3e-5``, ``data.datasets=[jacquard:/data/jq]``); a few short
aliases cover the knobs people change most (``backbone``, ``adapter``, ``prompt``, ``epochs``, ...).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from graspsam.structures.grasp_maps import MAP_OVERLAPS
from graspsam.structures.prompts import PROMPT_KINDS
from graspsam.utils.config import RemovedKeys, drop_removed_keys, is_number

PROMPT_TYPES = tuple(k for k in PROMPT_KINDS if k != "text")  # training prompts come from masks
PRECISIONS = ("32", "32-true", "bf16-mixed", "bf16-true", "16-mixed")
ARCHS = ("graspsam", "ggcnn", "grconvnet")


def bf16_cpu_warning(precision: str, accelerator: str) -> str | None:
    """What to warn when bfloat16 is asked of a CPU without bfloat16 units; None otherwise.

    Lightning accepts ``bf16-mixed`` on any CPU, but without AVX512-BF16 / AMX autocast emulates it:
    on an AVX2 CPU 15 GraspSAM training steps took ~10x as long as in float32 (docs/training.md)."""
    import torch

    from graspsam.modeling.fused_ops import cpu_bf16_supported

    if not str(precision).startswith("bf16"):
        return None
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    if not on_cpu or cpu_bf16_supported():
        return None
    return (f"precision {precision!r} on a CPU without bfloat16 units (AVX512-BF16 / AMX): bfloat16 is "
            "emulated and trains many times slower than float32; use precision 32 on this machine")


def _is_paper_strides(value: Any) -> bool:
    return value is None or (isinstance(value, (list, tuple)) and list(value) == [16])


# Decoder and object-zoom options of earlier versions (not the paper's), by section. Saved run configs
# and training checkpoints carry their keys at the defaults, which are what this version does.
REMOVED_KEYS: dict[str, RemovedKeys] = {
    "model.": {
        "early_strides": (_is_paper_strides, "null or [16]"),
        "angle_bins": (lambda v: is_number(v, 0), "0"),
        "angle_quality": (lambda v: v is False, "false"),
        "mask_shape": (lambda v: v is False, "false"),
    },
    "data.": {
        "zoom": (lambda v: is_number(v, 0), "0"),
        "zoom_min_side": (lambda v: is_number(v, 64), "64"),
        "zoom_prob": (lambda v: is_number(v, 0.5), "0.5"),
    },
    "loss.": {"angle_bin_weight": (lambda v: is_number(v, 1), "1.0")},
}


@dataclass
class ModelConfig:
    arch: str = "graspsam"  # graspsam | ggcnn | grconvnet (the baselines train on masked images)
    backbone: str = "efficient_sam_vitt"  # mobile_sam | efficient_sam_vitt | efficient_sam_vits | tiny
    adapter: str = "rein"  # rein | lora | none
    # "pretrained": the official SAM file from the weights cache (downloaded once); a path; or None
    # for random SAM weights (timing only). Test backbones without official weights ignore "pretrained".
    sam_checkpoint: str | None = "pretrained"
    # Start from every weight of a saved model of the same architecture: for GraspSAM a bundled name
    # such as graspsam_default, or a model folder / .safetensors file (fine-tuning a released model on
    # new data; sam_checkpoint is then not read, the saved model holds its SAM); for a baseline its
    # export or run folder (continuing its training).
    init_weights: str | None = None
    img_size: int | None = None  # None: the backbone's native size (1024)
    # GraspSAM only: the middle width of the grasp decoder's early-feature upsamplers (None: the
    # registered model's, e.g. 128 for MobileSAM). The exported config carries it.
    fusion_dim: int | None = None
    # Baselines only: their published input resolution (GG-CNN 300, GR-ConvNet 224) and channels.
    baseline_input_size: int | None = None
    baseline_modality: str = "rgb"  # rgb | depth | rgbd
    baseline_channels: int = 32  # GR-ConvNet channel_size
    baseline_dropout: float = 0.0  # GR-ConvNet dropout on the heads (published recipe: 0 or 0.1)

    @property
    def graspsam_name(self) -> str:
        return f"graspsam_{self.backbone}_{self.adapter}"


@dataclass
class DataConfig:
    # One or more "FORMAT:ROOT" specs; several are concatenated (training on Jacquard + Grasp-Anything).
    datasets: list[str] = field(default_factory=list)
    train_split: str = "train"  # the Base (seen) set minus the validation carve-out
    val_split: str = "val"  # never the test split: best-checkpoint selection must not see test data
    num_workers: int = 0
    max_train_samples: int | None = None  # cap, for smoke runs
    max_val_samples: int | None = None
    # Grasp-map targets where ground-truth rectangles overlap: "last" (GG-CNN, file order) or
    # "narrowest" (graspsam.structures.grasp_maps explains why).
    map_overlap: str = "last"
    # Training images only: "none" (the paper) or "dihedral" (a seeded one of the 8 quarter-turn /
    # mirror symmetries per sample and epoch; cached encoder features are kept per symmetry).
    augment: str = "none"


@dataclass
class PromptConfig:
    # What the paper trained with. A list (e.g. [box, 10points, 1point]) draws one of its kinds per
    # batch, seeded by the batch number; "mixed" is the official [box, 10points].
    train: str | list[str] = "10points"
    val: str = "10points"


GEOMETRY_REGIONS = ("object", "grasp")
AUGMENTS = ("none", "dihedral")


@dataclass
class LossConfig:
    mask_weight: float = 2.0  # lambda_1 (paper, Eq. 1)
    grasp_weight: float = 1.0  # lambda_2
    fg_weight: float = 1.0  # lambda_3 (paper, Eq. 2)
    bg_weight: float = 0.01  # lambda_4
    mask_loss: str = "mse"  # the paper: mse (on sigmoid probabilities); the official code: dice_bce
    quality_weight: float = 1.0
    cos_weight: float = 1.0
    sin_weight: float = 1.0
    width_weight: float = 1.0
    # Weight of the width error where the prediction is narrower than the target (1: the paper's
    # symmetric MSE; k > 1 fits an expectile above the mean). A too-narrow opening lands the fingers on
    # the object's top; a too-wide one costs clearance only.
    width_under_weight: float = 1.0
    # Which pixels supervise cos 2θ, sin 2θ and width. "object" is Eq. 2: the object mask (fg) and the
    # rest (bg), as quality. "grasp": only the pixels a ground-truth grasp fills (quality target >= 0.5).
    # The maps hold angle 0 / width 0 on every other pixel, so with "object" most object pixels teach
    # "horizontal, closed" and the predicted angles and openings shrink towards those values.
    geometry_region: str = "object"
    # Weight of a listwise ranking term on the quality map (0: off, the paper). The decoder executes the
    # highest peak, which MSE on a flat 0/1 target does not ask to be a positive: with several
    # near-equal peaks on an object, which one comes first is left to chance. The term is the
    # cross-entropy of "the top pixel is a ground-truth grasp pixel" under a softmax of
    # quality / rank_temperature over the whole map.
    quality_rank_weight: float = 0.0
    quality_rank_temperature: float = 0.1


@dataclass
class OptimConfig:
    lr: float = 1e-5
    weight_decay: float = 0.01  # torch's AdamW default, which the official code relied on
    betas: tuple[float, float] = (0.9, 0.999)
    scheduler: str = "cosine"  # cosine | constant
    min_lr: float = 1e-7  # the official eta_min
    # One cosine over the whole run (stepped per optimiser step). The official T_max=20 over 200 epochs
    # made the rate periodic; that is a bug we do not reproduce.


@dataclass
class TrainerConfig:
    epochs: int = 50
    batch_size: int = 8
    precision: str = "32"
    seed: int = 0
    accelerator: str = "auto"
    devices: int | str = 1
    num_nodes: int = 1
    strategy: str = "auto"  # "ddp" for multi-GPU / multi-node
    output_dir: str = "runs/graspsam"
    max_steps: int = -1  # when > 0, the run (and its cosine schedule) ends after this many steps
    # Wall-clock cap in minutes: the run stops cleanly there and keeps what it has (best checkpoint,
    # export). For a fixed time budget, set max_steps to what fits, so the schedule completes too.
    max_minutes: float | None = None
    checkpoint_every_n_steps: int = 500  # periodic checkpoint so a killed run resumes mid-epoch
    val_every_n_epochs: int = 1
    monitor: str = "val/loss"  # best-checkpoint selection on the validation split
    log_every_n_steps: int = 10
    loggers: list[str] = field(default_factory=lambda: ["csv", "tensorboard"])
    progress_bar: bool = True
    cache_features: bool = True  # no adapter: cache the frozen encoder's outputs after the first epoch
    cache_dir: str | None = None  # None: in memory; a folder: safetensors files (large datasets)
    resume: str | None = "auto"  # "auto": the run folder's last checkpoint if any; a path; None
    deterministic: bool = False
    # CPU runs on Linux/glibc: keep freed tensor memory for reuse instead of page-faulting large
    # tensors in again at every step (graspsam.utils.cpu_memory; process-wide, peak RSS stays).
    reuse_cpu_memory: bool = True


@dataclass
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def validate(self) -> TrainConfig:
        """Raise ``ValueError`` naming the first key with an unusable value."""
        m, t = self.model, self.trainer
        if m.arch not in ARCHS:
            raise ValueError(f"model.arch must be one of {ARCHS}, got {m.arch!r}")
        if m.adapter not in ("rein", "lora", "none"):
            raise ValueError(f"model.adapter must be rein, lora or none, got {m.adapter!r}")
        if m.baseline_modality not in ("rgb", "depth", "rgbd"):
            raise ValueError(
                f"model.baseline_modality must be rgb, depth or rgbd, got {m.baseline_modality!r}"
            )
        kinds = self.prompt.train if isinstance(self.prompt.train, (list, tuple)) else None
        if kinds is not None and (not kinds or any(k not in PROMPT_TYPES or k == "mixed" for k in kinds)):
            raise ValueError(f"prompt.train as a list takes one or more of "
                             f"{tuple(k for k in PROMPT_TYPES if k != 'mixed')}, got {list(kinds)!r}")
        for key in ("train", "val") if kinds is None else ("val",):
            value = getattr(self.prompt, key)
            if value not in PROMPT_TYPES:
                raise ValueError(f"prompt.{key} must be one of {PROMPT_TYPES}, got {value!r}")
        if self.loss.mask_loss not in ("mse", "dice_bce"):
            raise ValueError(f"loss.mask_loss must be mse or dice_bce, got {self.loss.mask_loss!r}")
        if self.data.augment not in AUGMENTS:
            raise ValueError(f"data.augment must be one of {AUGMENTS}, got {self.data.augment!r}")
        if m.fusion_dim is not None and (m.arch != "graspsam" or m.fusion_dim < 1):
            raise ValueError(f"model.fusion_dim is a GraspSAM option and must be >= 1, got {m.fusion_dim}")
        if m.fusion_dim is not None and m.fusion_dim > 4096:  # checked here, before any data is read
            raise ValueError(f"model.fusion_dim is {m.fusion_dim}; at most 4096 is supported")
        if m.img_size is not None and not 16 <= m.img_size <= 4096:
            raise ValueError(f"model.img_size must be in [16, 4096], got {m.img_size}")
        if self.data.map_overlap not in MAP_OVERLAPS:
            raise ValueError(f"data.map_overlap must be one of {MAP_OVERLAPS}, got {self.data.map_overlap!r}")
        if self.loss.width_under_weight <= 0:
            raise ValueError(f"loss.width_under_weight must be > 0, got {self.loss.width_under_weight}")
        if self.loss.geometry_region not in GEOMETRY_REGIONS:
            raise ValueError(f"loss.geometry_region must be one of {GEOMETRY_REGIONS}, "
                             f"got {self.loss.geometry_region!r}")
        if self.loss.quality_rank_weight < 0 or self.loss.quality_rank_temperature <= 0:
            raise ValueError("loss.quality_rank_weight must be >= 0 and loss.quality_rank_temperature > 0, "
                             f"got {self.loss.quality_rank_weight} and {self.loss.quality_rank_temperature}")
        if self.optim.scheduler not in ("cosine", "constant"):
            raise ValueError(f"optim.scheduler must be cosine or constant, got {self.optim.scheduler!r}")
        if str(t.precision) not in PRECISIONS:
            raise ValueError(f"trainer.precision must be one of {PRECISIONS}, got {t.precision!r}")
        if t.batch_size < 1 or t.epochs < 1:
            raise ValueError("trainer.batch_size and trainer.epochs must be >= 1")
        if t.max_minutes is not None and not t.max_minutes > 0:
            raise ValueError(f"trainer.max_minutes must be > 0 or null, got {t.max_minutes}")
        if self.optim.lr <= 0:
            raise ValueError(f"optim.lr must be > 0, got {self.optim.lr}")
        for spec in self.data.datasets:
            if ":" not in spec:
                raise ValueError(
                    f"data.datasets entry {spec!r} must be FORMAT:ROOT, e.g. jacquard:/data/jacquard"
                )
        bad = set(t.loggers) - {"csv", "tensorboard"}
        if bad:
            raise ValueError(f"trainer.loggers: unknown {sorted(bad)}; use csv and/or tensorboard")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return _from_dict(cls, data, "")


# Short names for the most used keys; each stands for the full dotted key.
ALIASES = {
    "dataset": "data.datasets",
    "datasets": "data.datasets",
    "arch": "model.arch",
    "backbone": "model.backbone",
    "adapter": "model.adapter",
    "img_size": "model.img_size",
    "image_size": "model.img_size",
    "prompt": "prompt.train",
    "batch_size": "trainer.batch_size",
    "epochs": "trainer.epochs",
    "precision": "trainer.precision",
    "seed": "trainer.seed",
    "lr": "optim.lr",
    "output_dir": "trainer.output_dir",
    "devices": "trainer.devices",
    "strategy": "trainer.strategy",
    "num_nodes": "trainer.num_nodes",
}


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"config section {where or '<root>'!r} must be a mapping, got {type(data).__name__}")
    if where in REMOVED_KEYS:
        data = drop_removed_keys(data, REMOVED_KEYS[where], "config", where)
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(
            f"unknown config key(s) {sorted(where + k for k in unknown)}; known: {sorted(names)}"
        )
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, f"{where}{name}.")
        else:
            kwargs[name] = _coerce(value, hint, where + name)
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Check/convert a YAML or command-line value against a field's type hint."""
    origin, args = get_origin(hint), get_args(hint)
    if value is None:
        if type(None) in args or hint is Any:
            return None
        raise ValueError(f"config key {key!r} cannot be null")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = _parse_scalar_list(value)
        if not isinstance(value, (list, tuple)):
            value = [value]
        item = args[0] if args else Any
        out = [_coerce(v, item, key) for v in value]
        return tuple(out) if origin is tuple else out
    if (args and type(None) in args) or (origin is not None and len(args) > 1):
        # Optional[X] / X | Y: try each alternative in order.
        errors = []
        for alt in args:
            if alt is type(None):
                continue
            try:
                return _coerce(value, alt, key)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"bad value for {key!r}")
    if hint is bool:
        if isinstance(value, bool):
            return value
        if str(value).lower() in ("true", "1", "yes", "on"):
            return True
        if str(value).lower() in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"config key {key!r} must be true/false, got {value!r}")
    if hint in (int, float):
        if isinstance(value, bool):
            raise ValueError(f"config key {key!r} must be a number, got {value!r}")
        try:
            number = (
                float(value) if hint is float else int(str(value), 10) if isinstance(value, str) else value
            )
        except ValueError:
            raise ValueError(f"config key {key} must be {hint.__name__}, got {value!r}") from None
        if hint is int and (not isinstance(number, int) or isinstance(number, bool)):
            if isinstance(number, float) and number.is_integer():
                return int(number)
            raise ValueError(f"config key {key!r} must be an integer, got {value!r}")
        return hint(number)
    if hint is str:
        if isinstance(value, (dict, list)):
            raise ValueError(f"config key {key!r} must be a string, got {value!r}")
        return str(value)
    return value


def _parse_scalar_list(text: str) -> list[str]:
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        text = text[1:-1]
    return [part.strip() for part in text.split(",") if part.strip()]


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``key=value`` strings; keys are dotted paths or :data:`ALIASES`. Returns a new config."""
    data = config.to_dict()
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must be key=value, e.g. optim.lr=1e-5")
        key, value = item.split("=", 1)
        key = ALIASES.get(key.strip(), key.strip())
        parts = key.split(".")
        section = data
        for part in parts[:-1]:
            if not isinstance(section, dict) or part not in section:
                raise ValueError(f"override {item!r}: unknown config section {part!r}")
            section = section[part]
        removed = REMOVED_KEYS.get(".".join(parts[:-1]) + ".", {})
        if not isinstance(section, dict) or (parts[-1] not in section and parts[-1] not in removed):
            raise ValueError(f"override {item!r}: unknown config key {key!r}")
        section[parts[-1]] = _yaml_scalar(value)
    return TrainConfig.from_dict(data)


def _yaml_scalar(text: str) -> Any:
    # YAML's scalar rules ("1e-5", "true", "null", "[a, b]") so overrides read like the config file.
    import yaml

    try:
        return yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        return text


def read_yaml_mapping(path: str | Path, what: str) -> dict[str, Any]:
    """A YAML file that must hold a mapping (empty: ``{}``); errors name ``what`` and the file."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must be a mapping")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """A validated :class:`TrainConfig` from an optional YAML file plus ``key=value`` overrides."""
    import yaml

    config = TrainConfig()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"config file {path} does not exist")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"config file {path} is not valid YAML: {exc}") from None
        try:
            config = TrainConfig.from_dict(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
    config = apply_overrides(config, list(overrides or []))
    return config.validate()


def save_config(config: TrainConfig, path: str | Path) -> None:
    import yaml

    data = config.to_dict()
    data["optim"]["betas"] = list(data["optim"]["betas"])
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False))
