"""Data for training: datasets from ``FORMAT:ROOT`` specs, a resumable seeded sampler, batching.

Batch contract (what :class:`~graspsam.training.module.GraspModule` consumes), for B images with P
prompts each (P = 1 in the paper's recipe) at input size S and map size h = S/4:

* ``image`` ``[B, 3, S, S]`` float, preprocessed for the backbone (baselines: the masked input
  ``[B, C, s, s]``);
* ``point_coords`` ``[B, P, N, 2]`` / ``point_labels`` ``[B, P, N]`` and/or ``box`` ``[B, P, 4]``, in
  model-input pixels (absent for box-only / points-only batches);
* ``mask``, ``quality``, ``angle_cos``, ``angle_sin``, ``width`` ``[B, P, h, w]`` targets;
* ``index`` ``[B]`` the sample's index in its dataset (the feature-cache key);
* ``dihedral`` ``[B]`` with ``data.augment=dihedral`` (training only): the symmetry applied
  (:func:`graspsam.data.transforms.dihedral_sample`), part of the cache key.

The transform that makes one such item from a dataset sample is called as
``transform(sample, rng=np.random.Generator, prompt=kind)``: every random choice (the prompt points)
comes from a generator seeded by (seed, epoch, index), so a run is reproducible and a resumed run sees
exactly the batches the killed one would have seen.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import lightning as L
import numpy as np
import torch
from PIL import Image
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler, Subset

from graspsam.data.prompts import PromptSampler
from graspsam.modeling.baselines import BASELINE_INPUT_SIZE, baseline_input, resize_square
from graspsam.structures.grasp_maps import draw_grasp_maps
from graspsam.training.config import TrainConfig

PROMPT_CHOICES_MIXED = ("box", "10points")  # the official 'default' mode: box or 10 points


class ResumableSampler(Sampler):
    """A per-epoch seeded permutation, sharded over ranks, that can skip the batches already trained.

    Yields ``(epoch, index, batch_number)`` so the dataset view can seed per-sample and per-batch
    choices without shared state (safe with worker processes).
    """

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        seed: int,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if num_samples < 1:
            raise ValueError("the training set is empty")
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        self.consumed_batches = 0  # advanced by the engine's callback when a batch is trained on
        self._skip_batches = 0
        self._skip_epoch = -1

    def __len__(self) -> int:
        # Every rank gets the same number of samples (pad by wrapping, as DistributedSampler does).
        return -(-self.num_samples // self.world_size)

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.consumed_batches = 0
        self.epoch = epoch

    def _order(self) -> np.ndarray:
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(self.num_samples)
        else:
            order = np.arange(self.num_samples)
        per_rank = len(self)
        total = per_rank * self.world_size
        if total > len(order):
            order = np.concatenate([order, order[: total - len(order)]])
        return order[self.rank : total : self.world_size]

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        order = self._order()
        skip = self._skip_batches if self._skip_epoch == self.epoch else 0
        self._skip_batches, self._skip_epoch = 0, -1
        self.consumed_batches = skip
        for pos in range(skip * self.batch_size, len(order)):
            yield (self.epoch, int(order[pos]), pos // self.batch_size)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "consumed_batches": self.consumed_batches, "seed": self.seed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state.get("seed", self.seed)) != self.seed:
            raise ValueError(
                f"resuming with seed {self.seed} but the checkpoint was trained with {state['seed']}"
            )
        self.epoch = int(state["epoch"])
        self._skip_epoch = self.epoch
        self._skip_batches = int(state["consumed_batches"])
        self.consumed_batches = self._skip_batches


class ResumableDataLoader(DataLoader):
    """A DataLoader Lightning saves and restores (``state_dict`` / ``load_state_dict``), so a run killed
    mid-epoch resumes at the next unseen batch instead of replaying or skipping part of the epoch."""

    def state_dict(self) -> dict[str, int]:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.sampler.load_state_dict(state)


class PromptedView(Dataset):
    """Applies the seeded transform; keys are ``(epoch, index, batch_number)`` or plain indices."""

    def __init__(
        self,
        dataset: Dataset,
        transform: Callable[..., dict[str, Any]] | None,
        seed: int,
        prompt: str | list[str],
        fixed: bool = False,
        augment: str = "none",
    ) -> None:
        self.dataset = dataset
        self.augment = augment
        self.fixed = fixed  # validation: the same prompts every epoch
        self.transform = transform
        self.seed = seed
        self.prompt = prompt

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: Any) -> dict[str, Any]:
        epoch, index, batch_no = key if isinstance(key, tuple) else (0, int(key), int(key))
        if self.fixed:
            epoch = 0
        prompt = self.prompt
        if prompt == "mixed" or isinstance(prompt, (list, tuple)):
            choices = PROMPT_CHOICES_MIXED if prompt == "mixed" else tuple(prompt)
            # One kind per batch (seeded by the batch number) so prompts stack into one tensor.
            choice = np.random.default_rng([self.seed, epoch, batch_no, 7]).integers(len(choices))
            prompt = choices[int(choice)]
        sample = self.dataset[index]
        dihedral = None
        if self.augment == "dihedral":
            from graspsam.data.transforms import dihedral_sample
            from graspsam.structures.dihedral import DIHEDRAL

            # Its own stream: the transform's draws (the prompt) keep theirs.
            dihedral = int(np.random.default_rng([self.seed, epoch, index, 3]).integers(DIHEDRAL))
            sample = dihedral_sample(sample, dihedral)
        if self.transform is not None:
            sample = self.transform(
                sample, rng=np.random.default_rng([self.seed, epoch, index]), prompt=prompt
            )
        sample = dict(sample)
        sample["index"] = index
        if dihedral is not None:
            sample["dihedral"] = dihedral
        return sample


def collate_batch(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors / arrays key by key; keys missing from some items are errors (mixed prompts)."""
    keys = set(items[0])
    for it in items[1:]:
        if set(it) != keys:
            raise ValueError(f"batch items disagree on keys: {sorted(keys ^ set(it))}")
    out: dict[str, Any] = {}
    for k in items[0]:
        values = [it[k] for it in items]
        v0 = values[0]
        if isinstance(v0, torch.Tensor):
            out[k] = torch.stack(values)
        elif isinstance(v0, np.ndarray):
            out[k] = torch.from_numpy(np.stack(values))
        elif isinstance(v0, (int, float, np.integer, np.floating)) and not isinstance(v0, bool):
            out[k] = torch.tensor(values)
        else:
            out[k] = values
    return out


def build_datasets(specs: list[str], split: str, **kwargs: Any) -> Dataset:
    """One dataset, or the concatenation of several, from ``FORMAT:ROOT`` specs."""
    from graspsam.data import build_dataset

    if not specs:
        raise ValueError(
            "no dataset: set data.datasets to a list of FORMAT:ROOT, e.g. [jacquard:/data/jacquard]"
        )
    parts = []
    for spec in specs:
        fmt, _, root = spec.partition(":")
        if not root:
            raise ValueError(f"dataset spec {spec!r} must be FORMAT:ROOT")
        parts.append(build_dataset(fmt, root, split=split, **kwargs))
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


def _limit(dataset: Dataset, n: int | None) -> Dataset:
    return dataset if n is None or n >= len(dataset) else Subset(dataset, range(n))


class GraspDataModule(L.LightningDataModule):
    """Train/val loaders. Datasets come from ``config.data.datasets`` unless given directly (tests,
    notebooks); ``transform`` defaults to :func:`graspsam.training.datamodule.default_transform`."""

    def __init__(
        self,
        config: TrainConfig,
        train_dataset: Dataset | None = None,
        val_dataset: Dataset | None = None,
        transform: Callable[..., dict[str, Any]] | None = None,
        use_transform: bool = True,
        model: Any = None,
    ) -> None:
        super().__init__()
        self.model = model  # GraspSAM: its input size / family / width_scale shape the transform
        self.config = config
        self._train = train_dataset
        self._val = val_dataset
        self._transform = transform
        self._use_transform = use_transform
        self.train_sampler: ResumableSampler | None = None

    def setup(self, stage: str | None = None) -> None:
        d = self.config.data
        if self._train is None:
            self._train = build_datasets(d.datasets, d.train_split)
        if self._val is None and d.val_split:
            self._val = build_datasets(d.datasets, d.val_split)
        if self._transform is None and self._use_transform:
            self._transform = default_transform(self.config, self.model)

    def _rank(self) -> tuple[int, int]:
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 0, 1
        return trainer.global_rank, trainer.world_size

    def steps_per_epoch(self, world_size: int = 1) -> int:
        n = len(_limit(self._train, self.config.data.max_train_samples))
        per_rank = -(-n // world_size)
        return -(-per_rank // self.config.trainer.batch_size)

    def train_dataloader(self) -> DataLoader:
        t, d = self.config.trainer, self.config.data
        data = _limit(self._train, d.max_train_samples)
        view = PromptedView(data, self._transform, t.seed, self.config.prompt.train,
                            augment=d.augment)
        rank, world = self._rank()
        self.train_sampler = ResumableSampler(len(view), t.batch_size, t.seed, True, rank, world)
        return ResumableDataLoader(
            view,
            batch_size=t.batch_size,
            sampler=self.train_sampler,
            num_workers=d.num_workers,
            collate_fn=collate_batch,
            persistent_workers=False,
        )

    def val_dataloader(self) -> DataLoader | list:
        if self._val is None:
            return []
        t, d = self.config.trainer, self.config.data
        data = _limit(self._val, d.max_val_samples)
        view = PromptedView(data, self._transform, t.seed + 1, self.config.prompt.val, fixed=True)
        rank, world = self._rank()
        # Fixed order and fixed prompts: the validation loss is comparable from epoch to epoch.
        sampler = ResumableSampler(len(view), t.batch_size, t.seed + 1, False, rank, world)
        return DataLoader(
            view,
            batch_size=t.batch_size,
            sampler=sampler,
            num_workers=d.num_workers,
            collate_fn=collate_batch,
        )


def default_transform(config: TrainConfig, model: Any = None) -> Callable[..., dict[str, Any]]:
    """The sample -> tensors transform for ``config`` (GraspSAM or a baseline).

    GraspSAM: :class:`graspsam.data.transforms.GraspSampleTransform` at the model's input size, resize
    mode of its family (MobileSAM: longest side + pad; EfficientSAM: stretch) and ``width_scale``.
    """
    if config.model.arch != "graspsam":
        return baseline_transform(config)
    if model is None:
        raise ValueError("the GraspSAM transform needs the model (input size, family, width_scale)")
    return graspsam_transform(int(model.img_size), str(model.family), float(model.width_scale),
                              map_overlap=config.data.map_overlap)


def graspsam_transform(
    img_size: int, family: str, width_scale: float, map_overlap: str = "last"
) -> Callable[..., dict[str, Any]]:
    from graspsam.data.transforms import GraspSampleTransform

    mode = "longest" if family == "mobile_sam" else "stretch"
    per_kind = {
        kind: GraspSampleTransform(
            img_size, mode=mode, stride=4, width_scale=width_scale,
            prompt=PromptSampler(kind, seed=0), map_overlap=map_overlap,
        )
        for kind in ("1point", "3points", "5points", "10points", "box")
    }

    def transform(sample: dict[str, Any], rng: np.random.Generator, prompt: str) -> dict[str, Any]:
        if prompt not in per_kind:
            raise ValueError(f"unknown training prompt {prompt!r}; choose from {sorted(per_kind)}")
        # The PromptSampler seeds from an index: draw that index from our (seed, epoch, sample) stream.
        t = per_kind[prompt](sample, int(rng.integers(0, 2**31 - 1)))
        out = {"image": t["image"], "mask": t["mask_lowres"][None]}
        for k in ("quality", "angle_cos", "angle_sin", "width"):
            out[k] = t[k][None]  # one prompt per image: [P=1, h, w]
        if "point_coords" in t:
            out["point_coords"] = t["point_coords"][None]
            out["point_labels"] = t["point_labels"][None]
        if "box" in t:
            out["box"] = t["box"][None]
        out["grasps"] = t["grasps"]  # input pixels: the validation success rate scores against them
        return out

    return transform


def baseline_transform(config: Any):
    """Training transform for the baselines: GT-masked input and maps at the network's resolution."""
    m = config.model
    size = m.baseline_input_size or BASELINE_INPUT_SIZE[m.arch]

    def transform(sample: dict[str, Any], rng: np.random.Generator | None = None, prompt: str | None = None):
        image, mask = sample["image"], np.asarray(sample["mask"], bool)
        h, w = mask.shape
        x = baseline_input(image, mask, sample.get("depth"), size, m.baseline_modality)
        grasps = sample["grasps"].scaled(size / w, size / h)
        maps = draw_grasp_maps(grasps, (size, size), width_scale=size / 2, stride=1.0,
                               overlap=config.data.map_overlap)
        small_mask = resize_square(mask.astype(np.uint8) * 255, size, Image.NEAREST) > 127
        out = {"image": torch.from_numpy(x), "mask": torch.from_numpy(small_mask[None].astype(np.float32))}
        for k, v in maps.as_tensors().items():
            out[k] = v[None]  # one prompt: [1, s, s]
        out["grasps"] = grasps  # network pixels, for the validation success rate
        return out

    return transform
