"""Write simulated scenes in the benchmarks' own layouts, so the dataset loaders read them unchanged.

Jacquard (single-object scenes), as the real files are (see ``peers.md`` §2.2 and the real samples)::

    <root>/<obj>/<v>_<obj>_RGB.png             RGB, uint8
    <root>/<obj>/<v>_<obj>_mask.png            grey uint8, 0 / 255
    <root>/<obj>/<v>_<obj>_grasps.txt          "x;y;theta;w;h" a line, CRLF; theta in degrees with the
                                               image y axis down (= -angle of the package convention),
                                               w = opening, h = jaw, pixels
    <root>/<obj>/<v>_<obj>_perfect_depth.tiff  float32 metres, LZW (floating-point predictor)
    <root>/<obj>/<v>_<obj>_stereo_depth.tiff   float32 metres, LZW, -1.0 = invalid, 0.1 mm steps
    <root>/<obj>/<v>_<obj>_camera.json         (extra) intrinsics, pose, scene parameters

Grasp-Anything (cluttered scenes), ``peers.md`` §2.3::

    <root>/image/<sha>.jpg                         RGB
    <root>/grasp_label_positive/<sha>_<k>.pt       float32 tensor [N, 6]: quality, x, y, w, h, theta_deg
    <root>/grasp_label_negative/<sha>_<k>.pt       same, quality < 0 (failed trials)
    <root>/mask/<sha>_<k>.npy                      uint8 {0, 1}
    <root>/scene_description/<sha>.pkl             pickled plain tuple (scene text, [object names])
    <root>/depth/<sha>.tiff, camera/<sha>.json     (extras) perfect depth, camera

``theta_deg`` is in [0, 180), y-down like Jacquard's. ``<k>`` indexes the object-name list. Objects
without a single successful trial get no label file (a dataset sample must have a ground truth).

Both write ``<root>/splits/{seen,unseen}.txt`` (Base/New keys: ``<v>_<obj>`` resp. ``<sha>_<k>``),
the files the loaders pick up. Every file is written to a temporary name and renamed, so a crash never
leaves a truncated file under its real name.
"""

from __future__ import annotations

import io
import json
import os
import pickle
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.sim.annotate import ObjectAnnotation
from graspsam.sim.scenes import Scene
from graspsam.structures.grasps import Grasps


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _jpg(array: np.ndarray, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _tiff(array: np.ndarray) -> bytes:
    import tifffile

    buf = io.BytesIO()
    # LZW as the real files, plus TIFF's floating-point predictor: a tilted camera sees no constant
    # runs, and plain LZW then stores 4.3 MB a 1024 px image instead of 1.4 MB. Every TIFF reader
    # that handles LZW floats (tifffile, Pillow, libtiff) decodes it.
    tifffile.imwrite(buf, np.ascontiguousarray(array, dtype=np.float32), compression="lzw", predictor=3)
    return buf.getvalue()


@dataclass(frozen=True)
class StereoDepthModel:
    """Parameters of :func:`stereo_depth`. The defaults are the plain renders' model."""

    noise: float = 0.001  # standard deviation per metre squared of distance (stereo error grows as d^2)
    edge_gradient: float = 0.004  # metres of depth change between neighbours that make an edge
    edge_dilation: int = 2  # pixels of holes on each side of an edge
    dropout: float = 0.002  # fraction of pixels invalid at random
    step: float = 1e-4  # quantisation step, metres

    def __post_init__(self) -> None:
        for name in ("noise", "edge_gradient", "dropout", "step"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"stereo depth model {name} must be a finite number, got {value!r}")
        if self.noise < 0 or self.edge_gradient <= 0 or self.step <= 0:
            raise ValueError("stereo depth model noise must be >= 0, edge_gradient and step > 0")
        if not 0 <= self.dropout <= 1:
            raise ValueError(f"stereo depth model dropout must be a fraction in [0, 1], got {self.dropout}")
        d = self.edge_dilation
        if not isinstance(d, int) or isinstance(d, bool) or d < 0:
            raise ValueError(f"stereo depth model edge_dilation must be a whole number >= 0, "
                             f"got {self.edge_dilation!r}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def stereo_depth(depth: np.ndarray, rng: np.random.Generator,
                 model: StereoDepthModel | None = None) -> np.ndarray:
    """A stereo-like depth: noise growing with distance, holes (-1) at depth edges and random dropouts,
    quantised.

    A model of the artefacts, not a stereo matcher: Jacquard's stereo files mark invalid pixels -1.
    """
    m = model or StereoDepthModel()
    d = depth.astype(np.float64)
    out = d + rng.normal(0.0, 1.0, d.shape) * m.noise * d**2
    gy, gx = np.gradient(np.nan_to_num(d, nan=0.0))
    edges = np.hypot(gx, gy) > m.edge_gradient
    from scipy.ndimage import binary_dilation

    holes = (binary_dilation(edges, iterations=m.edge_dilation) if m.edge_dilation > 0 else edges)
    holes = holes | (rng.random(d.shape) < m.dropout) | ~np.isfinite(d)
    out = np.round(out / m.step) * m.step  # 0.1 mm steps by default, far below the noise: compresses 4x
    out[holes] = -1.0
    return out.astype(np.float32)


def jacquard_lines(grasps: Grasps) -> str:
    """The grasps as Jacquard text: ``x;y;theta;w;h``, theta y-down degrees, CRLF after every line."""
    rows = []
    for (x, y), a, w, h in zip(grasps.center, grasps.angle, grasps.width, grasps.jaw):
        theta = -np.degrees(a)
        rows.append(f"{x:.5f};{y:.5f};{theta:.4f};{w:.4f};{h:.4f}\r\n")
    return "".join(rows)


def grasp_anything_tensor(grasps: Grasps, quality: float) -> Any:
    """[N, 6] float32 ``quality, x, y, w, h, theta_deg`` with theta y-down in [0, 180)."""
    import torch

    theta = (-np.degrees(grasps.angle)) % 180.0
    rows = np.stack([np.full(len(grasps), quality), grasps.center[:, 0], grasps.center[:, 1],
                     grasps.width, grasps.jaw, theta], axis=1) if len(grasps) else np.zeros((0, 6))
    return torch.from_numpy(rows.astype(np.float32))


class JacquardWriter:
    layout = "jacquard"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @staticmethod
    def key(view: int, name: str) -> str:
        return f"{view}_{name}"

    def write(self, scene: Scene, annotations: list[ObjectAnnotation], view: int,
              rng: np.random.Generator, depth_model: StereoDepthModel | None = None) -> list[dict[str, Any]]:
        """Write one single-object scene; returns the dataset samples written (key, split, files)."""
        if len(scene.objects) != 1:
            raise ValueError(f"the Jacquard layout holds single-object scenes, got {len(scene.objects)}")
        obj, ann = scene.objects[0], annotations[0]
        if not len(ann.positives):
            return []
        key = self.key(view, obj.name)
        folder = self.root / obj.name
        files = {
            "RGB.png": _png(scene.rgb),
            "mask.png": _png(scene.mask(0).astype(np.uint8) * 255),
            "grasps.txt": jacquard_lines(ann.positives).encode(),
            "perfect_depth.tiff": _tiff(scene.depth),
            "stereo_depth.tiff": _tiff(stereo_depth(scene.depth, rng, depth_model)),
            "camera.json": json.dumps({**scene.to_dict(), "annotation": ann.summary()}, indent=1).encode(),
        }
        paths = []
        for suffix, data in files.items():
            path = folder / f"{key}_{suffix}"
            _atomic_write(path, data)
            paths.append(str(path.relative_to(self.root)))
        return [{"key": key, "split": obj.split, "name": obj.name, "text": obj.text, "files": paths}]


class GraspAnythingWriter:
    layout = "grasp_anything"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def write(self, scene: Scene, annotations: list[ObjectAnnotation], sha: str,
              rng: np.random.Generator, depth_model: StereoDepthModel | None = None) -> list[dict[str, Any]]:
        """Write one scene under the id ``sha``; returns the samples (one per annotated object).

        With a ``depth_model`` a stereo-like depth is written too (``stereo_depth/<sha>.tiff``)."""
        import torch

        texts = [o.text for o in scene.objects]
        written: list[tuple[Path, bytes]] = [
            (self.root / "image" / f"{sha}.jpg", _jpg(scene.rgb)),
            (self.root / "scene_description" / f"{sha}.pkl",
             pickle.dumps((scene.description(), texts), protocol=4)),
            (self.root / "depth" / f"{sha}.tiff", _tiff(scene.depth)),
            (self.root / "camera" / f"{sha}.json",
             json.dumps({**scene.to_dict(), "annotation": [a.summary() for a in annotations]},
                        indent=1).encode()),
        ]
        if depth_model is not None:
            written.append((self.root / "stereo_depth" / f"{sha}.tiff",
                            _tiff(stereo_depth(scene.depth, rng, depth_model))))
        samples = []
        for k, (obj, ann) in enumerate(zip(scene.objects, annotations)):
            if not len(ann.positives):
                continue
            key = f"{sha}_{k}"
            buf = io.BytesIO()
            np.save(buf, scene.mask(k).astype(np.uint8), allow_pickle=False)
            written.append((self.root / "mask" / f"{key}.npy", buf.getvalue()))
            for folder, grasps, q in (("grasp_label_positive", ann.positives, 1.0),
                                      ("grasp_label_negative", ann.negatives, -1.0)):
                if folder.endswith("negative") and not len(grasps):
                    continue
                buf = io.BytesIO()
                torch.save(grasp_anything_tensor(grasps, q), buf)
                written.append((self.root / folder / f"{key}.pt", buf.getvalue()))
            samples.append({"key": key, "split": obj.split, "name": obj.name, "text": obj.text})
        if not samples:
            return []
        paths = []
        for path, data in written:
            _atomic_write(path, data)
            paths.append(str(path.relative_to(self.root)))
        for s in samples:
            s["files"] = paths
        return samples


def write_split_files(root: str | Path, samples: Iterable[dict[str, Any]]) -> tuple[int, int]:
    """``<root>/splits/seen.txt`` (Base) and ``unseen.txt`` (New), sorted; returns the counts."""
    seen = sorted({s["key"] for s in samples if s["split"] == "base"})
    unseen = sorted({s["key"] for s in samples if s["split"] == "new"})
    split_dir = Path(root) / "splits"
    _atomic_write(split_dir / "seen.txt", "".join(k + "\n" for k in seen).encode())
    _atomic_write(split_dir / "unseen.txt", "".join(k + "\n" for k in unseen).encode())
    return len(seen), len(unseen)
