"""Appearance randomisation at render time: how a scene looks, never where anything is.

A model trained on plain renders meets a real camera's image with colours, textures, light, lens and
sensor it has never seen. Rendering the same annotated scenes many ways closes part of that gap for
free: the physics labels stay valid because no object moves and every grasp rectangle follows the
camera (:func:`graspsam.sim.render.reproject_grasps`).

Each randomisation has its own switch in :class:`AppearanceConfig`:

* objects: a colour jittered around the recorded one, kept within the same colour name so the text
  prompt ("red object") stays true; a procedural texture (blotches or stripes) over the object; the
  object painted in two or three parts of different colours (a handle, a cap, a label: real objects
  are rarely one colour, and a click on one part must still select the whole object);
* table and background: a new table colour and a texture (blotches, wood-like grain or fine grain,
  drawn over the table's pixels), and a board of that table lying on a floor of another colour and
  texture, as in lab photographs;
* light: direction, colour, ambient, diffuse and specular levels, shadows;
* camera: distance and tilt redrawn within the annotated limits (the ranges the scene's camera was
  drawn from, optionally scaled by ``distance_scale``), the field of view jittered around the
  annotated 45 deg, looking at the same point of the table;
* sensor: exposure (gain and gamma), white balance, blur, noise and JPEG artefacts;
* depth: the stereo-like noise model of the written stereo depth (holes at depth edges, dropouts,
  quantisation; :class:`graspsam.sim.writers.StereoDepthModel`).

Every random draw comes from one generator seeded with ``(render seed, manifest seed, scene index)``,
in a fixed order that does not depend on the switches: turning one randomisation off leaves what the
others draw unchanged, and with all off the render is the plain one. The object parts, added after
the others, draw from a child of that seed, so renders without them keep their bytes.
"""

from __future__ import annotations

import colorsys
import io
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from graspsam.sim.camera import Camera, CameraRandomization, look_at
from graspsam.sim.object_parts import ObjectParts, child_generator, paint_parts, sample_parts
from graspsam.sim.scenes import CAMERA_DISTANCE, PALETTE, Scene
from graspsam.sim.world import Lighting, TableAppearance, sample_lighting
from graspsam.sim.writers import StereoDepthModel
from graspsam.utils.config import check_keys

TABLE_TEXTURES = ("plain", "blotches", "grain", "fine")  # drawn in the image, over a uniform table
OBJECT_TEXTURES = ("blotches", "stripes")
PRESETS = ("plain", "randomized")


@dataclass
class AppearanceConfig:
    """Switches and ranges of every randomisation; the defaults turn all of them off.

    A probability of 0 (or a False switch) turns that randomisation off; see :func:`preset` for the
    values of the ``randomized`` preset.
    """

    # objects
    object_colour: bool = False
    hue_jitter: float = 0.03  # fraction of the colour wheel
    saturation_range: tuple[float, float] = (0.75, 1.1)  # multipliers
    value_range: tuple[float, float] = (0.75, 1.15)
    object_texture_probability: float = 0.0
    object_texture_strength: tuple[float, float] = (0.1, 0.35)
    object_parts_probability: float = 0.0  # an object painted in differently coloured parts
    object_parts: tuple[int, int] = (2, 3)  # how many parts, inclusive range
    # table and background
    table: bool = False
    background_probability: float = 0.0  # a finite board of the table on a floor
    board_size: tuple[float, float] = (0.35, 0.9)  # metres, side of the board
    # light
    light: bool = False
    # camera
    camera: bool = False
    fov_jitter_deg: float = 4.0
    # Multipliers of the annotated distance limits: above 1 the camera also backs off, so objects
    # cover less of the image (real photographs show them smaller than the annotated views do).
    distance_scale: tuple[float, float] = (1.0, 1.0)
    # sensor
    exposure: bool = False
    gain_range: tuple[float, float] = (0.75, 1.35)
    gamma_range: tuple[float, float] = (0.8, 1.25)
    white_balance: float = 0.0  # largest per-channel gain change
    blur_probability: float = 0.0
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # pixels at 256 px (scaled with the image)
    noise_sigma: float = 0.0  # largest Gaussian noise, 0-255 units
    jpeg_probability: float = 0.0
    jpeg_quality: tuple[int, int] = (40, 92)
    # depth
    depth: bool = False
    depth_model: dict[str, float] = field(default_factory=lambda: {"noise": 0.002, "dropout": 0.01,
                                                                   "edge_dilation": 3})

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "bool" and not isinstance(value, bool):
                raise ValueError(f"appearance {f.name} must be true or false, got {value!r}")
            if f.type == "float" and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not math.isfinite(value)):
                raise ValueError(f"appearance {f.name} must be a finite number, got {value!r}")
        for name in ("object_texture_probability", "object_parts_probability", "background_probability",
                     "blur_probability", "jpeg_probability"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"appearance {name} must be a probability in [0, 1], got {p}")
        for name in ("saturation_range", "value_range", "object_texture_strength", "board_size",
                     "gain_range", "gamma_range", "blur_sigma", "jpeg_quality", "distance_scale",
                     "object_parts"):
            value = getattr(self, name)
            if (not isinstance(value, (list, tuple)) or len(value) != 2
                    or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
                    or not 0 <= value[0] <= value[1]):
                raise ValueError(f"appearance {name} must be a range [lo, hi] with 0 <= lo <= hi, "
                                 f"got {value!r}")
            setattr(self, name, (value[0], value[1]))
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise ValueError(f"appearance jpeg_quality must lie in [1, 100], got {list(self.jpeg_quality)}")
        if not all(isinstance(v, int) for v in self.object_parts) or self.object_parts[0] < 2:
            raise ValueError(f"appearance object_parts must be whole numbers of parts >= 2, "
                             f"got {list(self.object_parts)}")
        if self.distance_scale[0] <= 0:
            raise ValueError(f"appearance distance_scale must be above 0, got {list(self.distance_scale)}")
        if self.gamma_range[0] <= 0:
            raise ValueError(f"appearance gamma_range must be above 0, got {list(self.gamma_range)}")
        if min(self.hue_jitter, self.noise_sigma, self.fov_jitter_deg) < 0:
            raise ValueError("appearance hue_jitter, noise_sigma and fov_jitter_deg must be >= 0")
        if not 0 <= self.white_balance < 1:
            raise ValueError(f"appearance white_balance must be in [0, 1) (a channel gain 1 ± it), "
                             f"got {self.white_balance}")
        if self.fov_jitter_deg >= 40:
            raise ValueError(f"appearance fov_jitter_deg must be below 40 (the 45 deg field of view ± it), "
                             f"got {self.fov_jitter_deg}")
        if not isinstance(self.depth_model, dict):
            raise ValueError(f"appearance depth_model must be a mapping, got {self.depth_model!r}")
        StereoDepthModel(**self.depth_model)  # names an unknown key or a bad value

    @property
    def enabled(self) -> bool:
        """Whether anything is randomised (False: the plain, recorded look)."""
        return bool(self.object_colour or self.object_texture_probability or self.object_parts_probability
                    or self.table or self.background_probability or self.light or self.camera or self.exposure
                    or self.white_balance or self.blur_probability or self.noise_sigma
                    or self.jpeg_probability or self.depth)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AppearanceConfig:
        check_keys(cls, data, "appearance")
        kinds = {f.name: f.type for f in fields(cls)}
        clean = {k: tuple(v) if "tuple" in str(kinds[k]) and isinstance(v, list) else v
                 for k, v in data.items()}
        return cls(**clean)


def preset(name: str) -> AppearanceConfig:
    """``plain``: nothing randomised. ``randomized``: every randomisation on, with the ranges used for
    the bundled model's training renders."""
    if name == "plain":
        return AppearanceConfig()
    if name == "randomized":
        return AppearanceConfig(object_colour=True, object_texture_probability=0.5, table=True,
                                background_probability=0.5, light=True, camera=True, exposure=True,
                                white_balance=0.08, blur_probability=0.5, noise_sigma=5.0,
                                jpeg_probability=0.5, depth=True)
    raise ValueError(f"unknown appearance preset {name!r}; use one of {PRESETS} or a YAML file")


def load_appearance(spec: str | Path | dict[str, Any] | AppearanceConfig | None) -> AppearanceConfig | None:
    """An appearance from a preset name, a YAML file (``preset:`` plus overrides, or every key), a
    mapping or a config; None stays None (the plain look)."""
    if spec is None or isinstance(spec, AppearanceConfig):
        return spec
    if isinstance(spec, dict):
        data = dict(spec)
    elif str(spec) in PRESETS:
        return preset(str(spec))
    else:
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"appearance config not found: {path} (or use a preset: {PRESETS})")
        import yaml

        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML ({exc})") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{path}: an appearance config must be a mapping, got {type(data).__name__}")
    base = preset(str(data.pop("preset"))) if "preset" in data else AppearanceConfig()
    merged = {**base.to_dict(), **data}
    if isinstance(data.get("depth_model"), dict):  # key by key: a YAML sets one parameter, keeps the rest
        merged["depth_model"] = {**base.depth_model, **data["depth_model"]}
    return AppearanceConfig.from_dict(merged)


# ------------------------------------------------------------------------------------------------
# One scene's look
# ------------------------------------------------------------------------------------------------
@dataclass
class ObjectTexture:
    kind: str
    strength: float
    seed: int
    period: float  # pixels at 256 px
    angle: float


@dataclass
class Look:
    """What one render of one scene looks like; None fields keep the recorded appearance."""

    camera: Camera | None = None
    lighting: Lighting | None = None
    table: TableAppearance | None = None
    table_texture: ObjectTexture | None = None
    colours: list[tuple[float, float, float, float] | None] | None = None
    textures: list[ObjectTexture | None] = field(default_factory=list)
    parts: list[ObjectParts | None] = field(default_factory=list)
    background: dict[str, Any] | None = None
    gain: float = 1.0
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0
    jpeg_quality: int | None = None
    depth: StereoDepthModel | None = None


def _jitter_colour(rgba: list[float], cfg: AppearanceConfig, rng: np.random.Generator
                   ) -> tuple[float, float, float, float]:
    """A colour near ``rgba`` with the same nearest palette name (the prompt's colour word)."""
    name = _nearest(rgba[:3])
    h, s, v = colorsys.rgb_to_hsv(*rgba[:3])
    draws = rng.uniform(0, 1, (8, 3))  # a fixed number of draws, whatever is accepted
    for dh, ds, dv in draws:
        hh = (h + (2 * dh - 1) * cfg.hue_jitter) % 1.0
        ss = float(np.clip(s * (cfg.saturation_range[0] + ds * np.ptp(cfg.saturation_range)), 0, 1))
        vv = float(np.clip(v * (cfg.value_range[0] + dv * np.ptp(cfg.value_range)), 0, 1))
        rgb = colorsys.hsv_to_rgb(hh, ss, vv)
        if _nearest(rgb) == name:
            return (*map(float, rgb), float(rgba[3]))  # type: ignore[return-value]
    return tuple(map(float, rgba))  # type: ignore[return-value]


def _nearest(rgb: Any) -> str:
    return min(PALETTE, key=lambda k: sum((a - b) ** 2 for a, b in zip(PALETTE[k], rgb)))


def _table_target(camera: Camera) -> np.ndarray:
    """Where the optical axis meets the table plane (the point the camera looks at)."""
    o, d = camera.position, camera.pose[:3, 2]
    if d[2] > -1e-6:
        raise ValueError("the recorded camera does not look down at the table")
    return o + (-o[2] / d[2]) * d


def _jitter_camera(camera: Camera, kind: str, cfg: AppearanceConfig, u: np.ndarray) -> Camera:
    """Distance, tilt, azimuth and field of view redrawn within the annotated limits, same target and
    image up direction. ``u``: four uniform draws in [0, 1)."""
    limits = CameraRandomization(distance=CAMERA_DISTANCE[kind])
    target = _table_target(camera)
    # The range is scaled, not a new draw: the draws stay in the order the module docstring promises.
    lo, hi = limits.distance[0] * cfg.distance_scale[0], limits.distance[1] * cfg.distance_scale[1]
    dist = lo + u[0] * (hi - lo)
    tilt = math.radians(u[1] * limits.max_tilt_deg)
    azimuth = 2 * math.pi * u[2]
    eye = target + dist * np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth),
                                    math.cos(tilt)])
    up = -camera.pose[:3, 1].copy()  # the world direction at the top of the recorded image, levelled
    up[2] = 0.0
    fov = limits.fov_deg + (2 * u[3] - 1) * cfg.fov_jitter_deg
    return Camera(camera.width, camera.height, fov, look_at(eye, target, up), camera.near, camera.far)


def sample_look(cfg: AppearanceConfig, record: dict[str, Any], camera: Camera, rng: np.random.Generator,
                kind: str | None = None) -> Look:
    """Draw the look of one render of scene ``record`` seen by ``camera`` (the recorded camera at the
    render's image size)."""
    kind = kind or ("single" if len(record["objects"]) == 1 else "clutter")
    look = Look()
    n = len(record["objects"])
    # Each part draws the same numbers whether it is on or off (see the module docstring).
    colour_rng = np.random.default_rng(rng.integers(0, 2**63))
    texture_draws = rng.uniform(0, 1, (n, 6))
    table_draws = rng.uniform(0, 1, 9)
    background_draws = rng.uniform(0, 1, 8)
    light_rng = np.random.default_rng(rng.integers(0, 2**63))
    camera_draws = rng.uniform(0, 1, 4)
    sensor_draws = rng.uniform(0, 1, 12)
    if cfg.object_colour:
        look.colours = [(_jitter_colour(o["rgba"], cfg, colour_rng) if o["rgba"] is not None else None)
                        for o in record["objects"]]
    for k in range(n):
        d = texture_draws[k]
        on = d[0] < cfg.object_texture_probability
        look.textures.append(ObjectTexture(
            OBJECT_TEXTURES[int(d[1] * len(OBJECT_TEXTURES))],
            cfg.object_texture_strength[0] + d[2] * np.ptp(cfg.object_texture_strength),
            int(d[3] * 2**31), 4 + 20 * d[4], math.pi * d[5]) if on else None)
    if cfg.table:
        # Half the tables are near-neutral and light (lab benches, white boards, as in Cornell and
        # Jacquard photographs), half any colour.
        t = table_draws
        tint = np.array([1.0, 0.98 + 0.04 * t[1], 0.96 + 0.06 * t[2]])
        rgb = np.clip((0.6 + 0.38 * t[0]) * tint if t[5] < 0.5 else 0.25 + 0.7 * t[:3], 0.0, 1.0)
        # Bullet's texture on the table plane is one small image stretched over metres (blocks the
        # size of an object); a texture drawn over the table's pixels is finer and smoother.
        look.table = TableAppearance((*map(float, rgb), 1.0), "none", 0)  # type: ignore[arg-type]
        pattern = TABLE_TEXTURES[int(t[3] * len(TABLE_TEXTURES))]
        if pattern != "plain":
            period = {"blotches": 30.0, "grain": 6.0, "fine": 2.0}[pattern] * (1 + t[7])
            look.table_texture = ObjectTexture(pattern, 0.04 + 0.12 * t[6], int(t[4] * 2**31), period,
                                               math.pi * t[8])
    if background_draws[0] < cfg.background_probability:
        b = background_draws
        side = cfg.board_size[0] + b[1] * np.ptp(cfg.board_size)
        look.background = {
            "half_size": (side / 2, side / 2 * (0.7 + 0.6 * b[2])),
            "offset": ((b[3] - 0.5) * side * 0.5, (b[4] - 0.5) * side * 0.5),
            "angle": float(b[5] * math.pi / 2),
            "floor_rgb": tuple(float(v) for v in (0.15 + 0.5 * b[6]) * np.array([1.0, 0.9 + 0.15 * b[7],
                                                                                    0.8])),
            "floor_seed": int(b[7] * 2**31),
        }
    if cfg.light:
        look.lighting = sample_lighting(light_rng)
    if cfg.camera:
        look.camera = _jitter_camera(camera, kind, cfg, camera_draws)
    s = sensor_draws
    if cfg.exposure:
        look.gain = float(cfg.gain_range[0] + s[0] * np.ptp(cfg.gain_range))
        look.gamma = float(cfg.gamma_range[0] + s[1] * np.ptp(cfg.gamma_range))
    if cfg.white_balance:
        look.white_balance = tuple(float(1 + (2 * v - 1) * cfg.white_balance) for v in s[2:5])  # type: ignore[assignment]
    if s[5] < cfg.blur_probability:
        look.blur_sigma = float(cfg.blur_sigma[0] + s[6] * np.ptp(cfg.blur_sigma)) * camera.width / 256
    if cfg.noise_sigma:
        look.noise_sigma = float(s[7] * cfg.noise_sigma)
    if s[8] < cfg.jpeg_probability:
        lo, hi = cfg.jpeg_quality
        look.jpeg_quality = round(lo + s[9] * (hi - lo))
    if cfg.depth:
        look.depth = StereoDepthModel(**cfg.depth_model)
    look.parts = sample_parts(cfg.object_parts_probability, cfg.object_parts, n, child_generator(rng, 1))
    return look


# ------------------------------------------------------------------------------------------------
# Image-space effects
# ------------------------------------------------------------------------------------------------
def _pattern(kind: str, shape: tuple[int, int], period: float, angle: float, seed: int) -> np.ndarray:
    """A procedural pattern in [-1, 1] over an image: ``stripes``, ``grain`` (wood-like wavy lines),
    ``fine`` (pixel noise) or ``blotches`` (smooth noise); ``period`` in pixels."""
    h, w = shape
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    u = xx * math.cos(angle) + yy * math.sin(angle)
    if kind == "stripes":
        return np.sign(np.sin(2 * math.pi * u / max(period, 2.0)))
    if kind == "grain":
        v = -xx * math.sin(angle) + yy * math.cos(angle)
        rng = np.random.default_rng(seed)
        wobble = 3.0 * period * np.sin(2 * math.pi * v / (40 * period) + rng.uniform(0, 2 * math.pi))
        return np.sin(2 * math.pi * (u + wobble) / max(period, 2.0)) * 0.7 + rng.uniform(-0.3, 0.3, (h, w))
    if kind == "fine":
        from scipy.ndimage import gaussian_filter

        noise = gaussian_filter(np.random.default_rng(seed).normal(size=(h, w)), max(period / 4, 0.3))
        return np.clip(noise / (3 * noise.std() + 1e-9), -1, 1)
    from scipy.ndimage import gaussian_filter, zoom

    rng = np.random.default_rng(seed)
    cells = max(2, round(max(h, w) / max(period, 2.0)))
    coarse = rng.normal(size=(cells, cells))
    field_ = zoom(coarse, (h / cells, w / cells), order=1)[:h, :w]
    field_ = gaussian_filter(field_, max(period / 4, 0.5))
    return np.clip(field_ / (np.abs(field_).max() + 1e-9), -1, 1)


def apply_sensor(rgb: np.ndarray, scene: Scene, look: Look, rng: np.random.Generator) -> np.ndarray:
    """The image-space part of ``look`` on a rendered ``rgb``: background floor, object parts and textures,
    exposure, white balance, blur, noise and JPEG artefacts, in that order (a camera's)."""
    img = rgb.astype(np.float64) / 255.0
    seg = scene.rendering.segmentation
    if look.table_texture is not None:
        t = look.table_texture
        table = seg < 0
        pattern = _pattern(t.kind, seg.shape, t.period * seg.shape[1] / 256, t.angle, t.seed)
        img[table] *= (1.0 + t.strength * pattern[table])[:, None]
    if look.background is not None:
        img = _floor(img, scene, look.background)
    for k, obj in enumerate(scene.objects):
        part = look.parts[k] if k < len(look.parts) else None
        texture = look.textures[k] if k < len(look.textures) else None
        if part is None and texture is None:
            continue
        mask = seg == obj.body
        if not mask.any():
            continue
        if part is not None:  # colours first, then the texture over them
            paint_parts(img, mask, part)
        if texture is not None:
            scale = seg.shape[1] / 256
            pattern = _pattern(texture.kind, seg.shape, texture.period * scale, texture.angle, texture.seed)
            img[mask] *= (1.0 + texture.strength * pattern[mask])[:, None]
    img = np.clip(img * look.gain * np.asarray(look.white_balance)[None, None], 0.0, 1.0) ** look.gamma
    if look.blur_sigma > 0:
        from scipy.ndimage import gaussian_filter

        img = gaussian_filter(img, sigma=(look.blur_sigma, look.blur_sigma, 0))
    if look.noise_sigma > 0:
        img = img + rng.normal(0.0, look.noise_sigma / 255.0, img.shape)
    out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if look.jpeg_quality is not None:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(out).save(buf, format="JPEG", quality=look.jpeg_quality)
        buf.seek(0)
        out = np.asarray(Image.open(buf).convert("RGB")).copy()
    return out


def _floor(img: np.ndarray, scene: Scene, bg: dict[str, Any]) -> np.ndarray:
    """Table pixels outside the board become floor: the floor colour and a texture, shaded as the
    rendered table was (so shadows and light falloff stay)."""
    rendering = scene.rendering
    table = rendering.segmentation < 0
    pts = rendering.camera.point_cloud(np.nan_to_num(rendering.depth, nan=rendering.camera.far))
    c, s = math.cos(bg["angle"]), math.sin(bg["angle"])
    x = pts[..., 0] - bg["offset"][0]
    y = pts[..., 1] - bg["offset"][1]
    u, v = c * x + s * y, -s * x + c * y
    outside = table & ((np.abs(u) > bg["half_size"][0]) | (np.abs(v) > bg["half_size"][1]))
    if not outside.any():
        return img
    shade = img.mean(axis=2, keepdims=True) / max(float(np.median(img[table].mean(axis=1))), 1e-3)
    period = 6.0 * img.shape[1] / 256
    grain = _pattern("blotches", img.shape[:2], period, 0.0, int(bg["floor_seed"]))
    floor = np.asarray(bg["floor_rgb"])[None, None] * (1.0 + 0.25 * grain[..., None]) * shade
    out = img.copy()
    out[outside] = np.clip(floor[outside], 0.0, 1.0)
    return out
