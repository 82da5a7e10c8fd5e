"""Object sets for simulated scenes, with a deterministic Base/New split.

Four sources, all described by an :class:`ObjectSpec`:

* ``random_urdfs``: the 1,000 procedurally generated objects that ship with ``pybullet_data``
  (``random_urdfs/000`` ... ``999``). They are split by id the way the paper's protocol splits
  categories 70/30: ids whose last digit is 7, 8 or 9 are **New** (300 objects), the others **Base**
  (700). A rule on the id (not a seeded shuffle) keeps the split identical across versions, seeds and
  machines, so no generated test scene can leak a training object.
* ``everyday``: a dozen everyday models from ``pybullet_data`` (duck, teddy bear, mug, ...), an extra
  set of categories never seen in training; they are always **New**.
* ``tools``: 500 procedural tool-like objects of a handle and a head (:mod:`graspsam.sim.tools`),
  split by id with the ``random_urdfs`` rule (:func:`tool_objects`).
* user objects: any URDF or OBJ file (:func:`user_object`), split chosen by the user.

Names contain no underscore (``ru042``, ``duck``) because the Jacquard layout joins the view and the
object name with one (``<view>_<name>``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspsam.sim import tools

NUM_RANDOM_URDFS = 1000
NEW_LAST_DIGITS = (7, 8, 9)
SPLITS = ("base", "new")


@dataclass(frozen=True)
class ObjectSpec:
    """One graspable object model.

    ``path`` is a URDF (loaded with its own mass and friction) or an OBJ mesh (a rigid body built from
    its convex hull with ``mass``). ``scale`` multiplies the model's size. ``text`` is the phrase used
    for text prompts and Grasp-Anything scene descriptions.
    """

    name: str
    path: Path
    split: str
    text: str
    source: str  # "random_urdfs" | "everyday" | "tools" | "user"
    scale: float = 1.0
    mass: float = 0.1
    rgba: tuple[float, float, float, float] | None = None  # override colour (None: the model's own)
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if "_" in self.name or not self.name:
            raise ValueError(f"object name {self.name!r} must be non-empty and contain no '_'")
        if self.split not in SPLITS:
            raise ValueError(f"object {self.name!r}: split must be one of {SPLITS}, got {self.split!r}")
        if self.scale <= 0 or self.mass <= 0:
            raise ValueError(f"object {self.name!r}: scale and mass must be positive")

    @property
    def kind(self) -> str:
        return "urdf" if self.path.suffix.lower() == ".urdf" else "obj"


def pybullet_data_dir() -> Path:
    try:
        import pybullet_data
    except ImportError as exc:  # pragma: no cover - pybullet is an optional extra
        raise ImportError("graspsam.sim needs pybullet: pip install 'graspsam[sim]'") from exc
    return Path(pybullet_data.getDataPath())


def random_urdf_split(object_id: int) -> str:
    """'base' or 'new' for a ``random_urdfs`` id: the last digit 7, 8 or 9 makes it New (30%)."""
    if not 0 <= int(object_id) < NUM_RANDOM_URDFS:
        raise ValueError(f"random_urdfs id must be in [0, {NUM_RANDOM_URDFS}), got {object_id}")
    return _split_by_last_digit(object_id)


def _split_by_last_digit(object_id: int) -> str:
    return "new" if int(object_id) % 10 in NEW_LAST_DIGITS else "base"


def tool_split(tool_id: int) -> str:
    """'base' or 'new' for a ``tools`` id, by the ``random_urdfs`` rule (last digit 7, 8 or 9: New)."""
    tools.tool_kind(tool_id)  # checks the id
    return _split_by_last_digit(tool_id)


def tool_object(tool_id: int) -> ObjectSpec:
    """Procedural tool ``tool_id`` (:mod:`graspsam.sim.tools`), its URDF written to the cache first."""
    return ObjectSpec(name=f"tl{int(tool_id):03d}", path=tools.write_tool_urdf(tool_id),
                      split=tool_split(tool_id), text=tools.tool_kind(tool_id), source="tools",
                      mass=tools.tool_mass(tool_id))


def tool_objects(split: str = "all") -> list[ObjectSpec]:
    """Every ``tools`` object of a split ('base', 'new' or 'all'), in id order."""
    _check_split_arg(split)
    return [tool_object(i) for i in range(tools.NUM_TOOLS) if split in ("all", tool_split(i))]


def random_urdf(object_id: int) -> ObjectSpec:
    path = pybullet_data_dir() / "random_urdfs" / f"{object_id:03d}" / f"{object_id:03d}.urdf"
    if not path.is_file():
        raise FileNotFoundError(f"random_urdfs object {object_id:03d} not found at {path}")
    return ObjectSpec(
        name=f"ru{object_id:03d}",
        path=path,
        split=random_urdf_split(object_id),
        # The shapes are random blobs with no category; "object" is what a user would type.
        text="object",
        source="random_urdfs",
    )


def random_urdf_objects(split: str = "all") -> list[ObjectSpec]:
    """All ``random_urdfs`` objects of a split ('base', 'new' or 'all'), in id order."""
    _check_split_arg(split)
    ids = [i for i in range(NUM_RANDOM_URDFS) if split == "all" or random_urdf_split(i) == split]
    return [random_urdf(i) for i in ids]


# (name, path under pybullet_data, text, scale, mass). Scales bring every model to a graspable size for
# a 14 cm gripper (about 4-15 cm); masses are the models' own except the 1 kg mug, kept on purpose as
# the one heavy object.
_EVERYDAY = [
    ("duck", "duck_vhacd.urdf", "duck", 1.0, None),
    ("teddy", "teddy_vhacd.urdf", "teddy bear", 1.0, None),
    ("mug", "objects/mug.urdf", "mug", 1.0, None),
    ("lego", "lego/lego.urdf", "lego brick", 1.5, None),
    ("jenga", "jenga/jenga.urdf", "jenga block", 0.8, None),
    ("cube", "cube_small.urdf", "cube", 1.0, None),
    ("ball", "sphere_small.urdf", "ball", 1.0, None),
    ("block", "block.urdf", "wooden block", 1.0, None),
    ("cylinder", "toys/cylinder.obj", "toy cylinder", 0.8, 0.1),
    ("prism", "toys/prism.obj", "toy prism", 0.8, 0.1),
    ("toycube", "toys/cube.obj", "toy cube", 0.8, 0.1),
    ("torus", "torus/torus_textured.obj", "ring", 0.06, 0.1),
    ("bunny", "bunny.obj", "bunny", 0.06, 0.1),
]


def everyday_objects() -> list[ObjectSpec]:
    """The everyday models (always 'new': categories absent from any training set)."""
    root = pybullet_data_dir()
    out = []
    for name, rel, text, scale, mass in _EVERYDAY:
        path = root / rel
        if not path.is_file():
            raise FileNotFoundError(f"everyday object {name!r} not found at {path}")
        out.append(
            ObjectSpec(name=name, path=path, split="new", text=text, source="everyday", scale=scale,
                       mass=mass or 0.1)
        )
    return out


def user_object(
    path: str | Path,
    *,
    name: str | None = None,
    split: str = "new",
    text: str | None = None,
    scale: float = 1.0,
    mass: float = 0.1,
) -> ObjectSpec:
    """An object from the user's own URDF or OBJ file (an OBJ becomes a convex-hull rigid body)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"object file not found: {path}")
    if path.suffix.lower() not in (".urdf", ".obj"):
        raise ValueError(f"object file must be .urdf or .obj, got {path}")
    stem = name or re.sub(r"[^A-Za-z0-9-]+", "-", path.stem).strip("-") or "object"
    return ObjectSpec(name=stem.replace("_", "-"), path=path, split=split, text=text or path.stem,
                      source="user", scale=scale, mass=mass)


def object_set(name: str, split: str = "all") -> list[ObjectSpec]:
    """A named set: 'random_urdfs', 'everyday', 'all' (those two) or 'tools', filtered by split."""
    _check_split_arg(split)
    if name == "random_urdfs":
        objects = random_urdf_objects(split)
    elif name == "everyday":
        objects = [o for o in everyday_objects() if split in ("all", o.split)]
    elif name == "tools":
        objects = tool_objects(split)
    elif name == "all":
        objects = random_urdf_objects(split) + [o for o in everyday_objects() if split in ("all", o.split)]
    else:
        raise ValueError(f"unknown object set {name!r}; use 'random_urdfs', 'everyday', 'all' or 'tools'")
    if not objects:
        raise ValueError(f"object set {name!r} has no {split!r} objects")
    return objects


def _check_split_arg(split: str) -> None:
    if split not in ("all", *SPLITS):
        raise ValueError(f"split must be 'all', 'base' or 'new', got {split!r}")
