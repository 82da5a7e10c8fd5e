"""Validate a dataset folder without training: what ``graspsam data check`` reports.

Every sample found on disk is read (with every depth image that exists), whatever the split: per
sample the files found, image size, grasps parsed, rectangles skipped and why, mask area and
valid-depth fraction, or the error naming the file at fault. The summary adds totals and the
Base/New membership against the split lists.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.data.errors import DatasetError
from graspsam.data.registry import build_dataset


def _depth_kinds(dataset: Any) -> list[str]:
    return [d for d in dataset.depth_choices if d is not None]


def _depth_file(record: Any, kind: str) -> Path | None:
    files = record.files
    return files.get(f"{kind}_depth", files.get("depth"))


def check_dataset(
    format: str,
    root: str | Path,
    *,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """``{"samples": [...], "summary": {...}}``; raises :class:`DatasetError` only for folder-level
    problems (missing or empty root); per-sample problems are reported in the sample entry."""
    ds = build_dataset(format, root, split="all", **kwargs)
    records = ds.all_records if limit is None else ds.all_records[:limit]
    kinds = _depth_kinds(ds)
    samples = []
    reasons_total: dict[str, int] = {}
    for i, rec in enumerate(records):
        entry: dict[str, Any] = {
            "id": rec.id,
            "key": rec.key,
            "split": None if ds.splits is None else ds.splits.side(rec.key),
            "files": {k: p.is_file() for k, p in rec.files.items()},
        }
        try:
            s = ds.load(rec, depth=None)
            g = s["grasps"]
            entry.update(
                ok=True,
                image_size=[int(s["image"].shape[1]), int(s["image"].shape[0])],
                grasps=len(g),
                skipped=int(s["meta"]["skipped"]),
                skip_reasons=dict(s["meta"]["skip_reasons"]),
                mask_area=int(s["mask"].sum()),
                text=s["text"],
            )
            for k, v in entry["skip_reasons"].items():
                reasons_total[k] = reasons_total.get(k, 0) + v
            if len(g):
                entry["opening_px"] = [float(g.width.min()), float(g.width.max())]
            problems = []
            if len(g) == 0:
                problems.append("no valid grasp")
            if entry["mask_area"] == 0:
                problems.append("empty mask")
            valid_depth: dict[str, float] = {}
            for kind in kinds:
                path = _depth_file(rec, kind)
                if path is None or not path.is_file():
                    continue
                d = ds.load(rec, depth=kind)["depth"]
                valid_depth[kind] = float(np.isfinite(d).mean())
            if valid_depth:
                entry["valid_depth"] = valid_depth
            entry["warnings"] = problems
        except DatasetError as exc:
            entry.update(ok=False, error=str(exc), error_file=None if exc.path is None else str(exc.path))
        samples.append(entry)
        if progress is not None:
            progress(i + 1, len(records))
    ok = [s for s in samples if s["ok"]]
    summary: dict[str, Any] = {
        "format": ds.format,
        "root": str(ds.root),
        "samples_found": len(ds.all_records),
        "samples_checked": len(samples),
        "ok": len(ok),
        "errors": len(samples) - len(ok),
        "with_warnings": sum(1 for s in ok if s["warnings"]),
        "grasps": sum(s["grasps"] for s in ok),
        "skipped": sum(s["skipped"] for s in ok),
        "skip_reasons": reasons_total,
    }
    if ok:
        sizes = sorted({tuple(s["image_size"]) for s in ok})
        summary["image_sizes"] = [list(sz) for sz in sizes]
        summary["grasps_per_sample"] = [min(s["grasps"] for s in ok), max(s["grasps"] for s in ok)]
    if ds.splits is not None:
        sides = [s["split"] for s in samples]
        summary["split_counts"] = {
            "base": sides.count("base"),
            "new": sides.count("new"),
            "unlisted": sides.count(None),
        }
        found = {r.key for r in ds.all_records}
        summary["split_keys_missing"] = {
            name: sum(1 for k in ds.splits.parts[name] if k not in found)
            for name in ("trainval", "base", "new")
        }
    return {"samples": samples, "summary": summary}
