"""One training run for tests/test_training_resume_kills.py, killed by SIGKILL at a chosen moment.

Not a test module. ``python _resume_kill_run.py OUT HOOK STEP``: trains the tiny stand-in (resuming
from OUT's last.ckpt when there is one) and, when HOOK fires at global step STEP, kills its own
process with SIGKILL after every checkpoint callback of that hook ran: what a kill -9 right after a
checkpoint write does. HOOK ``none`` trains to the end.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import torch
from lightning.pytorch.callbacks import ModelCheckpoint

sys.path.insert(0, str(Path(__file__).parent))
from _training_standins import SquaresTensors, TinyGraspNet
from graspsam.training.config import load_config
from graspsam.training.datamodule import GraspDataModule
from graspsam.training.engine import train

EPOCHS, BATCH, TRAIN, VAL, EVERY = 6, 4, 12, 4, 2  # 3 batches an epoch, 18 steps, last.ckpt every 2


class KillAfterCheckpoints(ModelCheckpoint):
    """A checkpoint callback that saves nothing: Lightning runs checkpoint callbacks last, in order, so
    this one runs after the run's own checkpoints were written for the same hook."""

    def __init__(self, hook: str, step: int) -> None:
        super().__init__(dirpath=None, monitor=None, save_top_k=0, save_last=False)
        self.hook, self.step = hook, step

    @property
    def state_key(self) -> str:
        return "KillAfterCheckpoints"

    def state_dict(self) -> dict:
        return {}

    def _kill(self, hook: str, trainer) -> None:
        if hook == self.hook and trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)

    def on_train_batch_end(self, trainer, *args, **kwargs) -> None:
        self._kill("batch_end", trainer)

    def on_train_epoch_end(self, trainer, *args, **kwargs) -> None:
        self._kill("epoch_end", trainer)

    def on_validation_end(self, trainer, *args, **kwargs) -> None:
        self._kill("validation_end", trainer)

    def on_validation_batch_end(self, trainer, *args, **kwargs) -> None:
        self._kill("validation_batch", trainer)


def main(out: str, hook: str, step: int) -> None:
    torch.set_num_threads(1)
    cfg = load_config(None, [
        f"trainer.output_dir={out}", f"epochs={EPOCHS}", f"batch_size={BATCH}", "lr=3e-3",
        "trainer.loggers=[csv]", f"trainer.checkpoint_every_n_steps={EVERY}", "trainer.progress_bar=false",
        "trainer.accelerator=cpu", "optim.weight_decay=0",
    ])
    torch.manual_seed(1)
    model = TinyGraspNet()
    data = GraspDataModule(cfg, SquaresTensors(TRAIN), SquaresTensors(VAL, seed=1), use_transform=False)
    callbacks = [] if hook == "none" else [KillAfterCheckpoints(hook, step)]
    result = train(cfg, model=model, datamodule=data, callbacks=callbacks)
    print(f"global_step={result.global_step}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
