"""Training engine: the loss falls, a killed run resumes exactly, frozen features are cached."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
from _training_standins import SquaresTensors, TinyGraspNet
from graspsam.training.config import load_config
from graspsam.training.datamodule import GraspDataModule, ResumableSampler
from graspsam.training.engine import load_training_checkpoint, train
from graspsam.training.module import GraspModule


def _config(out: Path, *extra: str):
    return load_config(
        None,
        [
            f"trainer.output_dir={out}",
            "epochs=2",
            "batch_size=4",
            "lr=3e-3",
            "trainer.loggers=[csv]",
            "trainer.checkpoint_every_n_steps=1",
            "trainer.progress_bar=false",
            "trainer.accelerator=cpu",
            "optim.weight_decay=0",
            *extra,
        ],
    )


def _data(cfg):
    return GraspDataModule(cfg, SquaresTensors(16), SquaresTensors(8, seed=1), use_transform=False)


def _batch_loss(module: GraspModule, batch: dict) -> float:
    module.eval()
    with torch.no_grad():
        return float(module.criterion(module(batch), batch).total)


def test_tiny_model_loss_falls(tmp_path):
    cfg = _config(tmp_path / "run", "epochs=6", "trainer.checkpoint_every_n_steps=0")
    torch.manual_seed(0)
    model = TinyGraspNet()
    data = SquaresTensors(16)
    from graspsam.training.datamodule import collate_batch

    batch = collate_batch([data[i] for i in range(16)])
    before = _batch_loss(GraspModule(cfg, model), batch)
    result = train(cfg, model=model, datamodule=_data(cfg))
    after = _batch_loss(GraspModule(cfg, model), batch)
    assert result.global_step == 24
    assert after < 0.7 * before, (before, after)
    assert (tmp_path / "run" / "logs" / "metrics.csv").is_file()


def test_checkpoint_holds_only_trainable_weights_and_no_pickle(tmp_path):
    cfg = _config(tmp_path / "run", "epochs=1")
    model = TinyGraspNet(frozen_encoder=True)
    result = train(cfg, model=model, datamodule=_data(cfg))
    ckpt = Path(result.last_checkpoint)
    assert sorted(p.name for p in ckpt.iterdir()) == [
        "config.yaml",
        "model.safetensors",
        "state.json",
        "state.safetensors",
    ]
    weights = load_file(str(ckpt / "model.safetensors"))
    assert not any(k.startswith("model.image_encoder") for k in weights)
    assert any(k.startswith("model.decoder") for k in weights)
    state = load_training_checkpoint(ckpt)
    assert state["global_step"] == 4
    assert state["optimizer_states"][0]["state"], "optimiser moments are stored"
    assert best_is_not_test(result)


def best_is_not_test(result) -> bool:
    # Best checkpoint selection ran on the validation loader's loss.
    return result.best_checkpoint is not None and "val/loss" in result.metrics


class _Kill(Callback := L.pytorch.callbacks.Callback):
    def __init__(self, at_step: int) -> None:
        self.at_step = at_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step == self.at_step:
            raise RuntimeError("simulated kill")


class _RecordSteps(L.pytorch.callbacks.Callback):
    def __init__(self) -> None:
        self.steps: list[tuple[int, list[int]]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.steps.append((trainer.global_step, batch["index"].tolist()))


def test_resume_after_kill_is_identical_to_uninterrupted(tmp_path):
    torch.manual_seed(1)
    init = TinyGraspNet().state_dict()

    def fresh() -> TinyGraspNet:
        m = TinyGraspNet()
        m.load_state_dict(init)
        return m

    cfg_a = _config(tmp_path / "a", "trainer.log_every_n_steps=1")
    rec_a = _RecordSteps()
    res_a = train(cfg_a, model=fresh(), datamodule=_data(cfg_a), callbacks=[rec_a])

    cfg_b = _config(tmp_path / "b", "trainer.log_every_n_steps=1")
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(cfg_b, model=fresh(), datamodule=_data(cfg_b), callbacks=[_Kill(at_step=6)])  # mid epoch 2
    killed = load_training_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")
    # Lightning runs checkpoint callbacks last: the kill at step 6 leaves the step-5 checkpoint.
    assert killed["global_step"] == 5
    rec_b = _RecordSteps()
    res_b = train(cfg_b, model=fresh(), datamodule=_data(cfg_b), callbacks=[rec_b])

    assert res_b.global_step == res_a.global_step == 8
    # The resumed run starts at step 5 with exactly the batches the unbroken run trained on there.
    assert rec_b.steps == rec_a.steps[5:]
    wa = load_file(str(Path(res_a.last_checkpoint) / "model.safetensors"))
    wb = load_file(str(Path(res_b.last_checkpoint) / "model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)
    sa = load_training_checkpoint(res_a.last_checkpoint)["optimizer_states"][0]["state"]
    sb = load_training_checkpoint(res_b.last_checkpoint)["optimizer_states"][0]["state"]
    for k in sa:
        torch.testing.assert_close(sa[k]["exp_avg_sq"], sb[k]["exp_avg_sq"], rtol=0, atol=0)
    # The resumed run's log keeps the rows logged before the kill (Lightning's CSV logger deletes the
    # file) and does not repeat the steps trained again; per-step and validation rows equal the
    # unbroken run's. The resumed epoch's train/*_epoch means cover only the batches after the resume.
    log_a, log_b = (_csv_rows(tmp_path / r / "logs" / "metrics.csv") for r in ("a", "b"))
    assert [r["step"] for r in log_b] == [r["step"] for r in log_a]
    assert len({r["step"] for r in log_a if r["train/loss_step"]}) == 8
    for ra, rb in zip(log_a, log_b, strict=True):
        assert {k: v for k, v in ra.items() if not k.endswith("_epoch")} == \
            {k: v for k, v in rb.items() if not k.endswith("_epoch")}


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_a_kill_in_the_first_epoch_resumes_from_the_periodic_checkpoint(tmp_path):
    # Before the first validation the monitored val/loss does not exist yet; the periodic checkpoint
    # must not wait for it, or a run killed in its first epoch loses everything.
    cfg = _config(tmp_path / "run")
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(cfg, model=TinyGraspNet(), datamodule=_data(cfg), callbacks=[_Kill(at_step=3)])  # epoch 1 of 2
    killed = load_training_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")
    assert killed["global_step"] == 2
    rec = _RecordSteps()
    res = train(cfg, model=TinyGraspNet(), datamodule=_data(cfg), callbacks=[rec])
    assert rec.steps[0][0] == 2 and res.global_step == 8
    assert res.best_checkpoint and Path(res.best_checkpoint).name.startswith("best-")
    assert Path(res.last_checkpoint).name == "last.ckpt"


def test_a_resume_with_another_checkpoint_frequency_keeps_one_last_checkpoint(tmp_path):
    cfg = _config(tmp_path / "run")
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(cfg, model=TinyGraspNet(), datamodule=_data(cfg), callbacks=[_Kill(at_step=5)])
    cfg = _config(tmp_path / "run", "trainer.checkpoint_every_n_steps=2")  # the callback state differs
    res = train(cfg, model=TinyGraspNet(), datamodule=_data(cfg))
    names = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.startswith("last"))
    assert names == ["last.ckpt"] and res.global_step == 8
    assert load_training_checkpoint(tmp_path / "run" / "checkpoints" / "last.ckpt")["global_step"] == 8


def test_frozen_encoder_outputs_are_cached_after_first_epoch(tmp_path):
    cfg = _config(tmp_path / "run", "epochs=3", "trainer.checkpoint_every_n_steps=0")
    model = TinyGraspNet(frozen_encoder=True)
    train(cfg, model=model, datamodule=_data(cfg))
    # 16 train + 8 val images encoded once each; epochs 2 and 3 hit the cache.
    assert model.encode_calls == 16 + 8

    cfg2 = _config(
        tmp_path / "run2", "epochs=3", "trainer.checkpoint_every_n_steps=0", "trainer.cache_features=false"
    )
    model2 = TinyGraspNet(frozen_encoder=True)
    train(cfg2, model=model2, datamodule=_data(cfg2))
    assert model2.encode_calls == 3 * (16 + 8)


def test_sampler_is_seeded_sharded_and_skips_consumed_batches():
    a = list(ResumableSampler(10, 2, seed=3))
    assert a == list(ResumableSampler(10, 2, seed=3))
    assert sorted(i for _, i, _ in a) == list(range(10))
    r0 = [i for _, i, _ in ResumableSampler(10, 2, seed=3, rank=0, world_size=2)]
    r1 = [i for _, i, _ in ResumableSampler(10, 2, seed=3, rank=1, world_size=2)]
    assert sorted(r0 + r1) == list(range(10)) and not set(r0) & set(r1)
    s = ResumableSampler(10, 2, seed=3)
    s.load_state_dict({"epoch": 0, "consumed_batches": 2, "seed": 3})
    assert [i for _, i, _ in s] == [i for _, i, _ in a][4:]
    with pytest.raises(ValueError, match="seed"):
        s.load_state_dict({"epoch": 0, "consumed_batches": 2, "seed": 4})


def _image_samples(n: int, seed: int) -> list[dict]:
    from graspsam.structures.grasps import Grasps

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = rng.integers(0, 60, (128, 128, 3), dtype=np.uint8)
        x, y = (int(v) for v in rng.integers(40, 88, 2))
        m = np.zeros((128, 128), bool)
        m[y - 16 : y + 16, x - 16 : x + 16] = True
        img[m] = 220
        grasps = Grasps([[x, y]], 0.3, 40.0, 12.0, 1.0)
        out.append({"image": img, "mask": m, "grasps": grasps, "depth": None, "key": str(i), "split": "base"})
    return out


@pytest.mark.parametrize("adapter", [pytest.param("rein", marks=pytest.mark.slow), "none"])
def test_real_tiny_graspsam_trains_on_real_transform(adapter, tmp_path):
    pytest.importorskip("graspsam.data.transforms")
    from graspsam.training.datamodule import collate_batch, default_transform
    from graspsam.training.module import build_model

    cfg = _config(
        tmp_path / "run",
        "backbone=tiny",
        f"adapter={adapter}",
        "epochs=3",
        "lr=1e-3",
        "trainer.checkpoint_every_n_steps=0",
        "prompt=mixed",
    )
    torch.manual_seed(0)
    model = build_model(cfg.model)
    data = _image_samples(8, 0)
    tf = default_transform(cfg, model)
    batch = collate_batch(
        [tf(s, rng=np.random.default_rng(i), prompt="10points") for i, s in enumerate(data)]
    )
    assert batch["point_coords"].shape == (8, 1, 10, 2) and batch["quality"].shape == (8, 1, 32, 32)
    before = _batch_loss(GraspModule(cfg, model), batch)
    module_holder = []

    class Grab(L.pytorch.callbacks.Callback):
        def on_fit_end(self, trainer, pl_module):
            module_holder.append(pl_module)

    train(
        cfg,
        model=model,
        datamodule=GraspDataModule(cfg, data, _image_samples(2, 1), model=model),
        callbacks=[Grab()],
    )
    assert _batch_loss(GraspModule(cfg, model), batch) < before
    cache = module_holder[0].cache
    if adapter == "none":  # frozen SAM encoder: epochs 2 and 3 read the cache
        assert cache is not None and cache.misses == 8 + 2 and cache.hits == 2 * (8 + 2)
    else:  # Rein changes the encoder: nothing may be cached
        assert cache is None


def _trained_cache(cfg, model, data):
    """Train ``model`` on ``data`` (validation: two more samples); the module's feature cache."""
    holder = []

    class Grab(L.pytorch.callbacks.Callback):
        def on_fit_end(self, trainer, pl_module):
            holder.append(pl_module)

    train(cfg, model=model, datamodule=GraspDataModule(cfg, data, _image_samples(2, 1), model=model),
          callbacks=[Grab()])
    return holder[0].cache


def test_dihedral_augmentation_keys_the_feature_cache_by_symmetry(tmp_path):
    from graspsam.training.datamodule import PromptedView
    from graspsam.training.module import build_model

    cfg = _config(tmp_path / "run", "backbone=tiny", "adapter=none", "epochs=3", "data.augment=dihedral",
                  "trainer.checkpoint_every_n_steps=0")
    torch.manual_seed(0)
    data = _image_samples(8, 0)
    cache = _trained_cache(cfg, build_model(cfg.model), data)
    train_keys = [k for k in cache._memory if k.startswith("train_")]
    val_keys = sorted(k for k in cache._memory if k.startswith("val_"))
    # Every training image is cached under its symmetry; validation is never augmented.
    assert train_keys and all("_d" in k for k in train_keys) and val_keys == ["val_0", "val_1"]
    assert len({k.rsplit("_d", 1)[1] for k in train_keys}) > 1
    assert cache.misses == len(train_keys) + 2 and cache.hits + cache.misses == 3 * (8 + 2)
    # The symmetry is seeded by (seed, epoch, index): the same view gives the same sample.
    view = PromptedView(data, None, seed=0, prompt="10points", augment="dihedral")
    a, b = view[(1, 3, 0)], view[(1, 3, 0)]
    assert a["dihedral"] == b["dihedral"] and np.array_equal(a["image"], b["image"])


def test_a_list_of_training_prompts_draws_one_kind_per_batch(tmp_path):
    """prompt.train=[...] draws one kind per batch, seeded by the batch number (so a batch stacks);
    "mixed" is [box, 10points] with the same draws; a bad list names the kinds."""
    from graspsam.training.datamodule import PromptedView

    cfg = _config(tmp_path / "run", "prompt.train=[1point,box,10points]")
    assert cfg.prompt.train == ["1point", "box", "10points"]
    data = _image_samples(4, 0)

    def kinds(prompt):
        seen = []
        view = PromptedView(data, lambda s, rng, prompt: {"kind": prompt}, seed=0, prompt=prompt)
        for batch_no in range(40):
            seen.append(view[(0, batch_no % 4, batch_no)]["kind"])
            assert view[(1, (batch_no + 1) % 4, batch_no)]["kind"] != "mixed"
        return seen

    listed = kinds(["1point", "box", "10points"])
    assert set(listed) == {"1point", "box", "10points"}
    assert kinds(["1point", "box", "10points"]) == listed  # seeded
    mixed, pair = kinds("mixed"), kinds(["box", "10points"])
    assert mixed == pair and set(mixed) == {"box", "10points"}
    for bad in ("prompt.train=[]", "prompt.train=[box,mixed]", "prompt.train=[box,clicks]"):
        with pytest.raises(ValueError, match=r"prompt\.train as a list"):
            _config(tmp_path / "bad", bad)


@pytest.mark.parametrize("flag", [True, False])
def test_cpu_runs_switch_malloc_to_reuse_freed_memory(tmp_path, monkeypatch, flag):
    import graspsam.utils.cpu_memory as cpu_memory

    calls = []
    monkeypatch.setattr(cpu_memory, "reuse_freed_memory", lambda: calls.append(1) or True)
    cfg = _config(tmp_path / "run", "epochs=1", "trainer.checkpoint_every_n_steps=0",
                  f"trainer.reuse_cpu_memory={str(flag).lower()}")
    train(cfg, model=TinyGraspNet(), datamodule=_data(cfg))
    assert calls == ([1] if flag else [])


def test_reuse_freed_memory_on_glibc_and_its_absence_elsewhere(monkeypatch):
    import platform

    import graspsam.utils.cpu_memory as cpu_memory

    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert cpu_memory.reuse_freed_memory() is True
        assert cpu_memory.reuse_freed_memory() is True  # idempotent
    monkeypatch.setattr(cpu_memory, "_applied", False)
    monkeypatch.setattr(cpu_memory.sys, "platform", "darwin")
    assert cpu_memory.reuse_freed_memory() is False


def test_a_platform_without_glibc_is_reported(tmp_path, monkeypatch):
    import graspsam.utils.cpu_memory as cpu_memory

    monkeypatch.setattr(cpu_memory, "reuse_freed_memory", lambda: False)
    cfg = _config(tmp_path / "run", "epochs=1", "trainer.checkpoint_every_n_steps=0")
    with pytest.warns(UserWarning, match="reuse_cpu_memory needs glibc"):
        train(cfg, model=TinyGraspNet(), datamodule=_data(cfg))


def test_cached_frozen_features_equal_encode_image(tmp_path):
    """Without an adapter the cache keeps the encoder's outputs (the embedding and TinyViT's S/16
    early feature): decoding from the cache must see exactly what ``encode_image`` computes."""
    from graspsam.modeling.registry import build_graspsam

    cfg = _config(tmp_path / "run", "backbone=tiny", "adapter=none")
    model = build_graspsam("graspsam_tiny_none", backbone="mobile_sam_tiny").eval()
    module = GraspModule(cfg, model)
    assert module.cache is not None
    x = torch.randn(2, 3, model.img_size, model.img_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        direct = model.encode_image(x)
        missed = module._encode(x, ["train_0", "train_1"])
        hit = module._encode(x, ["train_0", "train_1"])
    assert module.cache.misses == 2 and module.cache.hits == 2
    assert direct.interm[0].shape[1] == model.img_size // 16
    for feats in (missed, hit):
        assert len(feats.interm) == 1 and torch.allclose(feats.interm[0], direct.interm[0])
        assert torch.allclose(feats.grasp_features, direct.grasp_features, atol=1e-6)
        assert torch.allclose(feats.mask_features, direct.mask_features, atol=1e-6)


def _assert_started_from(source: torch.nn.Module, fresh: torch.nn.Module, started: torch.nn.Module) -> None:
    """``started`` holds every weight of ``source``, which a freshly built ``fresh`` does not."""
    pairs = zip(fresh.state_dict().values(), source.state_dict().values())
    assert any(not torch.equal(a, b) for a, b in pairs)
    for (k, a), b in zip(started.state_dict().items(), source.state_dict().values()):
        assert torch.equal(a, b), k


def test_init_weights_starts_from_every_weight_of_a_saved_model(tmp_path):
    """model.init_weights: fine-tuning a released GraspSAM; another architecture is refused by key."""
    from graspsam.modeling.serialization import CheckpointError, save_graspsam
    from graspsam.training.module import build_model

    torch.manual_seed(1)
    source = build_model(_config(tmp_path / "a", "backbone=tiny", "adapter=rein").model)
    with torch.no_grad():  # a "trained" model: every weight moved from the seeded initialisation
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    saved = save_graspsam(source, tmp_path / "saved", self_contained=True)
    fresh = build_model(_config(tmp_path / "b", "backbone=tiny", "adapter=rein").model)
    started = build_model(_config(tmp_path / "c", "backbone=tiny", "adapter=rein",
                                  f"model.init_weights={saved}").model)
    _assert_started_from(source, fresh, started)
    with pytest.raises(CheckpointError, match="not this architecture"):
        build_model(_config(tmp_path / "d", "backbone=tiny", "adapter=none",
                            f"model.init_weights={saved}").model)
    with pytest.raises(CheckpointError, match="neither a bundled model"):
        build_model(_config(tmp_path / "e", "backbone=tiny", "model.init_weights=nowhere").model)


def test_init_weights_continues_a_saved_baseline(tmp_path):
    """model.init_weights on a baseline: every weight of its export; another baseline, modality or input
    size is refused by what differs."""
    import dataclasses
    import json

    from safetensors.torch import save_file

    from graspsam.modeling.serialization import CheckpointError
    from graspsam.training.engine import BASELINE_FORMAT
    from graspsam.training.module import build_model

    def saved_baseline(*extra: str) -> tuple[Path, torch.nn.Module]:
        cfg = _config(tmp_path / "src", "model.arch=ggcnn", "model.baseline_input_size=64", *extra).model
        torch.manual_seed(3)
        net = build_model(cfg)
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        out = tmp_path / f"export{len(list(tmp_path.glob('export*')))}"
        out.mkdir()
        save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out / "model.safetensors"))
        header = {"format": BASELINE_FORMAT, "arch": cfg.arch, "model": dataclasses.asdict(cfg)}
        (out / "config.json").write_text(json.dumps(header))
        return out, net

    export, source = saved_baseline()
    fresh = build_model(_config(tmp_path / "a", "model.arch=ggcnn", "model.baseline_input_size=64").model)
    started = build_model(_config(tmp_path / "b", "model.arch=ggcnn", "model.baseline_input_size=64",
                                  f"model.init_weights={export}").model)
    _assert_started_from(source, fresh, started)
    depth_export, _ = saved_baseline("model.baseline_modality=depth")
    refused = [  # (what differs, configured model, saved baseline)
        ("input_size", ("model.arch=ggcnn", "model.baseline_input_size=96"), export),
        ("arch", ("model.arch=grconvnet", "model.baseline_input_size=64"), export),
        ("in_channels", ("model.arch=ggcnn", "model.baseline_input_size=64"), depth_export),
    ]
    for i, (what, model_args, saved) in enumerate(refused):
        with pytest.raises(CheckpointError, match=what):
            build_model(_config(tmp_path / f"refused{i}", *model_args, f"model.init_weights={saved}").model)
    with pytest.raises(CheckpointError, match="not a path"):
        build_model(_config(tmp_path / "f", "model.arch=ggcnn", "model.init_weights=nowhere").model)


def test_a_fine_tuned_model_exports_with_its_frozen_sam(tmp_path):
    """A run started from a saved model (model.init_weights) has no SAM file to point to: its export
    carries every weight and loads on its own, the frozen SAM being the saved model's."""
    from graspsam.inference.loading import load_model
    from graspsam.modeling.serialization import save_graspsam
    from graspsam.training.module import build_model

    source = build_model(_config(tmp_path / "a", "backbone=tiny", "adapter=none").model)
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    saved = save_graspsam(source, tmp_path / "saved", self_contained=True)
    cfg = _config(tmp_path / "run", "backbone=tiny", "adapter=none", "epochs=1",
                  "trainer.checkpoint_every_n_steps=0", f"model.init_weights={saved}")
    _trained_cache(cfg, build_model(cfg.model), _image_samples(4, 0))
    tuned = load_model(str(tmp_path / "run" / "export"))
    frozen = {k: v for k, v in source.state_dict().items() if k.startswith("sam.image_encoder.")}
    assert frozen and all(torch.equal(tuned.state_dict()[k], v) for k, v in frozen.items())


def test_max_minutes_caps_the_run_by_wall_clock(tmp_path):
    """``trainer.max_minutes`` reaches Lightning as its time limit; a cap that is not positive is
    refused by name."""
    from graspsam.training.config import TrainConfig
    from graspsam.training.engine import build_trainer

    cfg = TrainConfig.from_dict({"data": {"datasets": ["jacquard:x"]},
                                 "trainer": {"max_minutes": 1.5, "loggers": [], "accelerator": "cpu"}})
    trainer, _ = build_trainer(cfg.validate(), tmp_path)
    timer = [c for c in trainer.callbacks if type(c).__name__ == "Timer"]
    assert timer and timer[0]._duration == pytest.approx(90.0)
    uncapped, _ = build_trainer(TrainConfig.from_dict({"data": {"datasets": ["jacquard:x"]},
                                                       "trainer": {"loggers": [], "accelerator": "cpu"}}),
                                tmp_path / "b")
    assert not [c for c in uncapped.callbacks if type(c).__name__ == "Timer"]
    zero = TrainConfig.from_dict({"data": {"datasets": ["jacquard:x"]}, "trainer": {"max_minutes": 0}})
    with pytest.raises(ValueError, match=r"trainer\.max_minutes"):
        zero.validate()
