"""Checks that need a CUDA device (``pytest -m gpu``; skipped where torch sees none).

Run on a GPU machine by ``benchmarks/gpu_check.sh``: the bundled model on the GPU gives the CPU's
grasps, a 1024-px training step of MobileSAM + Rein runs and updates only the trainable parts, and a
one-GPU DistributedDataParallel step runs over NCCL.
"""

from __future__ import annotations

import os
import socket

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.gpu,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def test_bundled_model_on_the_gpu_gives_the_cpus_grasps():
    from PIL import Image

    from graspsam import GraspPredictor, load_model
    from graspsam.modeling.registry import weights_dir

    image = np.asarray(Image.open(weights_dir().parent / "assets" / "example_scene.png").convert("RGB"))
    results = {}
    for device in ("cpu", "cuda"):
        predictor = GraspPredictor(load_model("graspsam_default"), device=device)
        predictor.set_image(image)
        results[device] = predictor.predict(point_coords=[[120, 140]], point_labels=[1], top_k=5)
    cpu, gpu = results["cpu"], results["cuda"]
    assert len(cpu.grasps) == len(gpu.grasps) > 0
    assert np.abs(cpu.grasps.center[0] - gpu.grasps.center[0]).max() <= 1.0  # pixels
    assert (cpu.mask & gpu.mask).sum() / max(1, (cpu.mask | gpu.mask).sum()) > 0.99


def test_a_1024_px_training_step_updates_only_the_trainable_parts():
    from graspsam.modeling.registry import build_graspsam
    from graspsam.training.losses import GraspLoss

    model = build_graspsam("graspsam_mobile_sam_rein").cuda().train()
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not p.requires_grad}
    optim = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    images = torch.randn(1, 3, 1024, 1024, device="cuda")
    out = model(images, point_coords=torch.full((1, 1, 10, 2), 512.0, device="cuda"),
                point_labels=torch.ones(1, 1, 10, dtype=torch.long, device="cuda"))
    target = {k: torch.rand(1, 1, 256, 256, device="cuda") for k in ("mask", "quality", "angle_cos",
                                                                    "angle_sin", "width")}
    loss = GraspLoss()(out, target).total
    loss.backward()
    optim.step()
    assert torch.isfinite(loss)
    for name, p in model.named_parameters():
        if not p.requires_grad:
            assert torch.equal(p, frozen[name]), f"frozen parameter {name} moved"
    assert torch.cuda.max_memory_allocated() > 0


def test_one_gpu_ddp_step_over_nccl():
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from graspsam.modeling.registry import build_graspsam

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("nccl", rank=0, world_size=1)
    try:
        model = DistributedDataParallel(build_graspsam("graspsam_tiny_rein").cuda(), device_ids=[0])
        size = model.module.img_size
        out = model(torch.randn(2, 3, size, size, device="cuda"),
                    point_coords=torch.full((2, 1, 1, 2), size / 2, device="cuda"),
                    point_labels=torch.ones(2, 1, 1, dtype=torch.long, device="cuda"))
        fields = ("mask", "quality", "angle_cos", "angle_sin", "width")
        sum(getattr(out, k).float().mean() for k in fields).backward()
        assert dist.get_backend() == "nccl"
        grads = [p.grad for p in model.parameters() if p.requires_grad and p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads)
    finally:
        dist.destroy_process_group()
