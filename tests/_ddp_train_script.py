"""Run by tests/test_training_ddp.py: two CPU ranks (gloo) train the stand-in; each writes its weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _training_standins import SquaresTensors, TinyGraspNet
from graspsam.training.config import load_config
from graspsam.training.datamodule import GraspDataModule
from graspsam.training.engine import train


class _Dump(L.pytorch.callbacks.Callback):
    def __init__(self, out: Path) -> None:
        self.out, self.seen = out, []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.seen += batch["index"].tolist()

    def on_train_end(self, trainer, pl_module):
        flat = torch.cat([p.detach().flatten() for p in pl_module.model.parameters()])
        (self.out / f"rank{trainer.global_rank}.json").write_text(
            json.dumps(
                {
                    "world": trainer.world_size,
                    "backend": str(torch.distributed.get_backend()),
                    "weights": flat.tolist(),
                    "seen": self.seen,
                }
            )
        )


def main(out: str) -> None:
    torch.set_num_threads(1)
    out_dir = Path(out)
    cfg = load_config(
        None,
        [
            f"trainer.output_dir={out_dir / 'run'}",
            "epochs=1",
            "batch_size=2",
            "lr=1e-2",
            "trainer.loggers=[csv]",
            "trainer.progress_bar=false",
            "trainer.accelerator=cpu",
            "trainer.devices=2",
            "trainer.strategy=ddp",
            "trainer.checkpoint_every_n_steps=0",
        ],
    )
    torch.manual_seed(0)  # the same initial weights on both ranks, as DDP also broadcasts
    dm = GraspDataModule(cfg, SquaresTensors(8), SquaresTensors(4, seed=1), use_transform=False)
    train(cfg, model=TinyGraspNet(), datamodule=dm, callbacks=[_Dump(out_dir)])


if __name__ == "__main__":
    main(sys.argv[1])
