"""Procedural tool-like objects: a handle and a head, as household tools are built.

``random_urdfs`` are compact blobs. The objects people photograph for grasping (Cornell's brushes,
markers, bottles, spatulas) are mostly long, with a thin part a hand takes and a bulky or flat part
it does not, and a centre of mass off the middle. ``tools`` is a set of such shapes made of Bullet
primitives (boxes, cylinders), seeded by their id, so that a model also learns what one click on a
handle means and where such an object can be lifted.

Five kinds, by ``id % 5``: ``brush`` (handle + flat block head), ``hammer`` (handle + a crossbar
head), ``spatula`` (flat strip + a wide disc), ``marker`` (body + a wider cap), ``bottle`` (body +
neck + cap, lying on its side). Sizes in metres fit the 14 cm gripper. The URDF of id ``i`` is a
pure function of (``TOOL_VERSION``, ``i``) and is written once into the cache
(``$GRASPSAM_CACHE/sim_objects``), so a manifest that names ``tl042`` renders the same object on any
machine. The objects themselves, with their Base/New split, are :func:`graspsam.sim.objects.tool_objects`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graspsam.utils.cache import cache_root

__all__ = ["NUM_TOOLS", "TOOL_KINDS", "TOOL_VERSION", "tool_kind", "tool_mass", "tool_parts", "tool_urdf",
           "write_tool_urdf"]

NUM_TOOLS = 500
TOOL_VERSION = 1  # bump when tool_parts draws other shapes: the cache keeps one folder per version
TOOL_KINDS = ("brush", "hammer", "spatula", "marker", "bottle")
# Bulk density of the primitives (kg/m^3): plastic and wood tools are lighter than water. Masses are
# clipped to what the gripper's simulated friction holds (the random_urdfs weigh 0.1 kg).
_DENSITY = 450.0
_MASS_RANGE = (0.02, 0.25)


@dataclass(frozen=True)
class Primitive:
    """One box, cylinder or disc of a tool, in the tool's frame (x along the handle, z up when lying).

    ``size``: a box's (x, y, z) extents; a cylinder's (length along x, radius, unused 0); a disc's
    (thickness along z, radius, unused 0).
    """

    shape: str
    size: tuple[float, float, float]
    centre: tuple[float, float, float]

    @property
    def volume(self) -> float:
        if self.shape == "box":
            return float(np.prod(self.size))
        length, radius, _ = self.size
        return float(np.pi * radius**2 * length)

    @property
    def extents(self) -> np.ndarray:
        """Axis-aligned (x, y, z) extents."""
        if self.shape == "box":
            return np.asarray(self.size, float)
        length, radius, _ = self.size
        if self.shape == "disc":
            return np.array([2 * radius, 2 * radius, length])
        return np.array([length, 2 * radius, 2 * radius])


def tool_kind(tool_id: int) -> str:
    """The kind of tool ``tool_id`` (one of :data:`TOOL_KINDS`)."""
    if isinstance(tool_id, bool) or not 0 <= int(tool_id) < NUM_TOOLS:
        raise ValueError(f"tool id must be in [0, {NUM_TOOLS}), got {tool_id!r}")
    return TOOL_KINDS[int(tool_id) % len(TOOL_KINDS)]


def tool_parts(tool_id: int) -> tuple[str, list[Primitive]]:
    """The kind and the primitives of tool ``tool_id`` (deterministic)."""
    kind = tool_kind(tool_id)
    rng = np.random.default_rng([TOOL_VERSION, int(tool_id)])
    u = rng.uniform
    if kind == "brush":
        r, length = u(0.007, 0.012), u(0.07, 0.12)
        hl, hw, ht = u(0.04, 0.07), u(0.025, 0.045), u(0.015, 0.025)
        parts = [Primitive("cylinder", (length, r, 0), (length / 2, 0, 0)),
                 Primitive("box", (hl, hw, ht), (length + hl / 2, 0, 0))]
    elif kind == "hammer":
        r, length = u(0.007, 0.011), u(0.09, 0.14)
        hx, hy, hz = u(0.02, 0.03), u(0.05, 0.09), u(0.02, 0.03)
        parts = [Primitive("cylinder", (length, r, 0), (length / 2, 0, 0)),
                 Primitive("box", (hx, hy, hz), (length + hx / 2, 0, 0))]
    elif kind == "spatula":
        w, t, length = u(0.012, 0.02), u(0.005, 0.009), u(0.09, 0.13)
        dr, dt = u(0.02, 0.035), u(0.005, 0.009)
        # A disc lying flat: a cylinder whose axis is z, written (length=dt along z, radius dr).
        parts = [Primitive("box", (length, w, t), (length / 2, 0, 0)),
                 Primitive("disc", (dt, dr, 0), (length + dr * 0.8, 0, 0))]
    elif kind == "marker":
        r, length = u(0.006, 0.011), u(0.09, 0.13)
        cl = u(0.025, 0.045)
        parts = [Primitive("cylinder", (length, r, 0), (length / 2, 0, 0)),
                 Primitive("cylinder", (cl, r + u(0.001, 0.003), 0), (length + cl / 2, 0, 0))]
    else:  # bottle
        r, length = u(0.018, 0.03), u(0.06, 0.11)
        nr, nl = u(0.007, 0.011), u(0.02, 0.035)
        cap = u(0.01, 0.02)
        parts = [Primitive("cylinder", (length, r, 0), (length / 2, 0, 0)),
                 Primitive("cylinder", (nl, nr, 0), (length + nl / 2, 0, 0)),
                 Primitive("cylinder", (cap, nr + 0.002, 0), (length + nl + cap / 2, 0, 0))]
    return kind, parts


def _inertial(parts: list[Primitive]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and the diagonal inertia of a solid box of the parts' bounds (about
    the centre of mass): a coarse tensor, but with the real centre, which is what makes a grasp on
    the far end of a handle tip the tool."""
    volumes = np.array([p.volume for p in parts])
    centres = np.array([p.centre for p in parts], float)
    com = (volumes[:, None] * centres).sum(0) / volumes.sum()
    mass = float(np.clip(volumes.sum() * _DENSITY, *_MASS_RANGE))
    lo = np.min([np.asarray(p.centre) - p.extents / 2 for p in parts], axis=0)
    hi = np.max([np.asarray(p.centre) + p.extents / 2 for p in parts], axis=0)
    dx, dy, dz = hi - lo
    inertia = mass / 12 * np.array([dy**2 + dz**2, dx**2 + dz**2, dx**2 + dy**2])
    return mass, com, inertia


def _geometry(p: Primitive, com: np.ndarray) -> str:
    x, y, z = (np.asarray(p.centre) - com).tolist()
    if p.shape == "box":
        geom = '<box size="{:.6f} {:.6f} {:.6f}"/>'.format(*p.size)
    else:
        geom = f'<cylinder length="{p.size[0]:.6f}" radius="{p.size[1]:.6f}"/>'
    # A URDF cylinder's axis is z: a disc keeps it, a handle-like cylinder is turned onto x.
    rpy = "0 1.5707963 0" if p.shape == "cylinder" else "0 0 0"
    return f'<origin xyz="{x:.6f} {y:.6f} {z:.6f}" rpy="{rpy}"/><geometry>{geom}</geometry>'


def tool_mass(tool_id: int) -> float:
    """Tool ``tool_id``'s mass in kg."""
    return _inertial(tool_parts(tool_id)[1])[0]


def tool_urdf(tool_id: int) -> str:
    """The URDF text of tool ``tool_id``: one link, a visual and a collision shape per primitive,
    its frame at the centre of mass."""
    kind, parts = tool_parts(tool_id)
    mass, com, (ixx, iyy, izz) = _inertial(parts)
    shapes = []
    for p in parts:
        g = _geometry(p, com)
        shapes.append(f'    <visual>{g}<material name="m"><color rgba="0.6 0.6 0.6 1"/></material></visual>')
        shapes.append(f"    <collision>{g}</collision>")
    body = "\n".join(shapes)
    return (
        f'<?xml version="1.0"?>\n<robot name="tool{int(tool_id):03d}">\n  <link name="{kind}">\n'
        '    <contact><lateral_friction value="1.0"/></contact>\n'
        f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass:.6f}"/>'
        f'<inertia ixx="{ixx:.9f}" ixy="0" ixz="0" iyy="{iyy:.9f}" iyz="0" izz="{izz:.9f}"/></inertial>\n'
        f"{body}\n  </link>\n</robot>\n"
    )


def tools_cache_dir() -> Path:
    """``$GRASPSAM_CACHE/sim_objects/tools-v<TOOL_VERSION>`` (default cache ~/.cache/graspsam)."""
    return cache_root() / "sim_objects" / f"tools-v{TOOL_VERSION}"


def write_tool_urdf(tool_id: int) -> Path:
    """The cached URDF file of tool ``tool_id``, written first where missing or not this version's."""
    text = tool_urdf(tool_id)
    path = tools_cache_dir() / f"tl{int(tool_id):03d}.urdf"
    if not path.is_file() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        # Written aside and renamed: parallel workers never read a half-written file.
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path
