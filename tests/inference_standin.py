"""A tiny analytic stand-in for GraspSAM, so the predictor's coordinate handling can be checked exactly.

Its maps put a quality peak, a disc-shaped mask and a known angle/width at the prompt's location
(the mean of the foreground points, or the box centre) in model-input pixels. A predictor that maps
coordinates correctly therefore returns the grasp at the prompt in original image pixels.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from PIL import Image
from torch import nn

from graspsam.modeling.sam import Transform, make_transform

ANGLE = 0.4  # radians, package convention
OPENING = 12.0  # model-input pixels


class StandInGraspSAM(nn.Module):
    def __init__(self, img_size: int = 64, family: str = "mobile_sam") -> None:
        super().__init__()
        self.img_size = img_size
        self.family = family
        self.width_scale = img_size / 2
        self.weight = nn.Parameter(torch.zeros(1))  # gives the predictor a device
        self.decode_calls: list[int] = []

    def preprocess(self, image: np.ndarray) -> tuple[torch.Tensor, Transform]:
        s = self.img_size
        transform = make_transform(self.family, s, image.shape[:2])
        ih, iw = transform.input_size
        size = (iw, ih)
        resized = np.asarray(Image.fromarray(image).resize(size, Image.BILINEAR))
        canvas = np.zeros((s, s, 3), np.float32)
        canvas[: resized.shape[0], : resized.shape[1]] = resized
        return torch.from_numpy(canvas).permute(2, 0, 1)[None] / 255.0, transform

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        return images

    def decode(self, features, point_coords=None, point_labels=None, boxes=None):
        from types import SimpleNamespace

        s4 = self.img_size // 4
        if boxes is not None:
            targets = (boxes[0, :, :2] + boxes[0, :, 2:]) / 2
        else:
            fg = (point_labels[0] == 1).float()[..., None]
            targets = (point_coords[0] * fg).sum(1) / fg.sum(1).clamp(min=1)
        p = targets.shape[0]
        self.decode_calls.append(p)
        yy, xx = torch.meshgrid(torch.arange(s4) + 0.5, torch.arange(s4) + 0.5, indexing="ij")
        xx, yy = xx * 4, yy * 4  # model-input pixel centres of the map cells
        d2 = (xx[None] - targets[:, 0, None, None]) ** 2 + (yy[None] - targets[:, 1, None, None]) ** 2
        quality = torch.exp(-d2 / (2 * 6.0**2))
        mask = 8.0**2 - d2  # positive inside a disc of radius 8
        ones = torch.ones_like(quality)
        return SimpleNamespace(
            mask=mask[None],
            quality=quality[None],
            angle_cos=(ones * math.cos(2 * ANGLE))[None],
            angle_sin=(ones * math.sin(2 * ANGLE))[None],
            width=(ones * OPENING / self.width_scale)[None],
        )


def tiny_grounding_dino(seed: int = 0):
    """A randomly initialised ~0.8 M-parameter Grounding DINO and its processor; nothing downloaded.

    Configuration from ``notes/weights_backbones.md`` §5: Swin with 4 one-block stages, a one-layer
    BERT with a 12-word vocabulary (the tokenizer is built from that vocabulary: no hub access).
    """
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoProcessor,
        SwinConfig,
    )

    try:  # without torchvision transformers falls back to the PIL processor anyway; ask for it directly
        from transformers import GroundingDinoImageProcessorPil as ImageProcessor
    except ImportError:  # pragma: no cover - older transformers
        from transformers import GroundingDinoImageProcessor as ImageProcessor

    swin = SwinConfig(
        embed_dim=24,
        depths=[1, 1, 1, 1],
        num_heads=[1, 2, 3, 4],
        window_size=7,
        out_features=["stage2", "stage3", "stage4"],
    )
    bert = BertConfig(
        vocab_size=64, hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64
    )
    config = GroundingDinoConfig(
        backbone_config=swin,
        text_config=bert,
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_queries=20,
        max_text_len=32,
        encoder_n_points=2,
        decoder_n_points=2,
    )
    torch.manual_seed(seed)
    model = GroundingDinoForObjectDetection(config).eval()
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "rigid", "object", "mug", "red", "the"]
    tokenizer = BertTokenizerFast(vocab={w: i for i, w in enumerate(words)})
    processor = GroundingDinoProcessor(
        image_processor=ImageProcessor(size={"shortest_edge": 128, "longest_edge": 128}), tokenizer=tokenizer
    )
    return model, processor


class LiveServer:
    """Run an ASGI app with uvicorn on a free loopback port in a background thread."""

    def __init__(self, app) -> None:
        import socket
        import threading

        import uvicorn

        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        sock.close()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", access_log=False)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        import time

        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
