"""Synthetic progressive-assembly RGB-D scenes, written in the 6DAPose or the BOP layout.

At step t the parts ``order[:t]`` stand assembled on a table; the target ``order[t]`` and the parts
still to come lie loose beside them, upright, at random non-overlapping places with random yaw.
Cameras follow the original 6DAPose generator (render_icp_data.py): the camera *body* (base_link,
x forward) at distance 0.25-0.5625 m, elevation 35-65 degrees and any azimuth around the scene,
oriented by ``R.from_euler('xyz', [0, elevation, azimuth + 180])`` so that its x axis looks at the
scene; the depth optical frame (z forward, x right, y down) is mounted on the body with the ROS
rotation and a small offset, so a reader that takes the body pose for the optical one is visibly off.

Domain randomisation (a network trained on flat colours learns a colour lookup, see
`pvra-viz synth --colours` in docs/commands.md):
shared, metallic-looking part colours, random light direction and ambient level, cast shadows,
a textured table of random colour, the assembly's place and yaw, optional distractor objects and
(``noise=True``) depth and colour sensor noise. Everything is drawn from numpy Generators seeded by
(seed, step, view): the same seed gives the same bytes.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from pvra_viz import geometry
from pvra_viz.datasets import files
from pvra_viz.datasets.noise import NoiseModel, clean_rgb, noisy_depth, noisy_rgb
from pvra_viz.datasets.render import Camera, Lighting, Material, Renderer, SceneObject, Table
from pvra_viz.kits.spec import Kit

# Bump whenever the output for a given seed and config changes: the demo dataset cache keys on it.
GENERATOR_VERSION = 1

FORMATS = ("6dapose", "bop")
COLOUR_MODES = ("metal", "distinct")
LIGHTING_MODES = ("random", "fixed")
LAYOUT_MODES = ("view", "step")

TABLE_Z = 0.838  # the original generator's table top (world z, metres)
DISTANCE_RANGE = (0.25, 0.5625)  # metres, the original's {0.25, 0.3125, ..., 0.5625}
ELEVATION_RANGE = (35.0, 65.0)  # degrees, the original's {35, 50, 65}

# Depth optical frame in the camera body frame (ROS: body x forward, y left, z up; optical z forward,
# x right, y down) with a made-up sensor mount offset (metres).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BODY_OPTICAL = geometry.make_T(R_BODY_OPTICAL, [0.012, -0.0175, 0.021])

METALS = [Material((0.78, 0.79, 0.80), 0.55, 30.0),  # aluminium
          Material((0.56, 0.57, 0.59), 0.60, 40.0),  # steel
          Material((0.36, 0.37, 0.39), 0.50, 40.0),  # dark steel
          Material((0.10, 0.10, 0.11), 0.35, 20.0)]  # black anodised
OTHERS = [Material((0.74, 0.60, 0.34), 0.50, 30.0),  # brass
          Material((0.84, 0.84, 0.81), 0.15, 10.0),  # white plastic
          Material((0.16, 0.30, 0.62), 0.15, 12.0),  # blue print
          Material((0.68, 0.16, 0.13), 0.15, 12.0),  # red print
          Material((0.22, 0.52, 0.26), 0.15, 12.0),  # green print
          Material((0.85, 0.47, 0.12), 0.15, 12.0),  # orange print
          Material((0.80, 0.72, 0.55), 0.10, 8.0)]  # beige
DISTINCT = [(0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.40, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]
TABLE_COLOURS = [(0.55, 0.42, 0.30), (0.72, 0.60, 0.45), (0.50, 0.50, 0.52), (0.82, 0.82, 0.80), (0.27, 0.24, 0.22),
                 (0.35, 0.40, 0.45)]


@dataclass(frozen=True)
class SynthConfig:
    """Options of the generator (the CLI's flags; defaults are the CLI's defaults)."""

    views_per_step: int = 8
    seed: int = 0
    width: int = 640
    height: int = 480
    format: str = "6dapose"
    noise: bool = False  # depth noise ~ z^2, edge dropout, colour gain and noise
    colours: str = "metal"  # "metal": shared greys / metals / a few paints drawn per view; "distinct": one fixed colour per part
    lighting: str = "random"  # "random": light direction, ambient, table colour per view; "fixed"
    layout: str = "view"  # "view": a new table layout per view; "step": one layout per step, the camera moves (the original)
    distractors: int = 0  # up to this many random boxes / cylinders per layout
    hfov_deg: float = 60.0  # horizontal field of view (Gazebo's default camera)
    shadows: bool = True
    max_depth_m: float = 2.5  # sensor range: farther surfaces (the floor) get no depth
    depth_scale: float | None = None  # mm per depth unit; default 1.0 (6DAPose), 0.1 (BOP)
    split: str = "train"  # BOP split folder
    noise_model: NoiseModel = field(default_factory=NoiseModel)

    def __post_init__(self):
        checks = [(self.format in FORMATS, f"format must be one of {FORMATS}, got {self.format!r}"),
                  (self.colours in COLOUR_MODES, f"colours must be one of {COLOUR_MODES}, got {self.colours!r}"),
                  (self.lighting in LIGHTING_MODES, f"lighting must be one of {LIGHTING_MODES}, got {self.lighting!r}"),
                  (self.layout in LAYOUT_MODES, f"layout must be one of {LAYOUT_MODES}, got {self.layout!r}"),
                  (self.views_per_step >= 1, f"views per step must be >= 1, got {self.views_per_step}"),
                  (16 <= self.width <= 8192 and 16 <= self.height <= 8192,
                   f"width and height must be in 16..8192, got {self.width}x{self.height}"),
                  (self.distractors >= 0, f"distractors must be >= 0, got {self.distractors}"),
                  (5.0 <= self.hfov_deg <= 150.0, f"horizontal field of view must be in 5..150 degrees, got {self.hfov_deg}"),
                  (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
                  (self.depth_scale is None or self.depth_scale > 0, f"depth scale must be > 0, got {self.depth_scale}")]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def resolved_depth_scale(self) -> float:
        if self.depth_scale is not None:
            return float(self.depth_scale)
        return 1.0 if self.format == "6dapose" else 0.1

    def K(self) -> np.ndarray:
        f = (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        d = asdict(self)
        d["noise_model"] = asdict(self.noise_model)
        return d


@dataclass
class SynthView:
    """One generated frame with everything a writer needs."""

    step: int
    view: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32, 0 = no measurement (noise applied if asked)
    labels: np.ndarray  # (H, W) uint8, 1 + index into kit.order
    K: np.ndarray
    T_world_body: np.ndarray
    T_world_cam: np.ndarray  # depth optical frame
    T_world_part: dict[str, np.ndarray]
    amodal_mask: Callable[[str], np.ndarray]  # part -> (H, W) bool, ignoring occluders
    depth_exact: np.ndarray | None = None


@dataclass
class _PartGeom:
    vertices: np.ndarray  # part frame, metres
    faces: np.ndarray
    radius: float  # footprint: max horizontal distance of a vertex from the origin
    zmin: float


@dataclass
class Layout:
    step: int
    T_world_part: dict[str, np.ndarray]
    objects: list[SceneObject]
    table: Table
    centre: np.ndarray  # (3,) what the cameras look at


def _rng(seed: int, step: int, view: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, step, view, purpose]))


def _yaw(angle: float) -> np.ndarray:
    return Rotation.from_euler("z", angle).as_matrix()


def _jitter(m: Material, rng: np.random.Generator, amount: float = 0.06) -> Material:
    alb = np.clip(np.asarray(m.albedo) * (1 + rng.uniform(-amount, amount)) + rng.uniform(-0.02, 0.02, 3), 0, 1)
    return Material(tuple(float(a) for a in alb), m.specular, m.shininess)


def camera_pose(look_at: np.ndarray, distance: float, elevation_deg: float, azimuth_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_body, T_world_optical) of the original generator's camera around ``look_at``."""
    phi, theta = math.radians(elevation_deg), math.radians(azimuth_deg)
    pos = np.asarray(look_at, float) + distance * np.array([math.cos(phi) * math.cos(theta),
                                                            math.cos(phi) * math.sin(theta), math.sin(phi)])
    R = Rotation.from_euler("xyz", [0.0, elevation_deg, azimuth_deg + 180.0], degrees=True).as_matrix()
    T_world_body = geometry.make_T(R, pos)
    return T_world_body, T_world_body @ T_BODY_OPTICAL


class SceneSampler:
    """Draws table layouts, cameras and lighting for a kit, and renders views."""

    def __init__(self, kit: Kit, config: SynthConfig):
        self.kit = kit
        self.config = config
        self.K = config.K()
        self.geom: dict[str, _PartGeom] = {}
        for name in kit.order:
            mesh = kit.parts[name].mesh
            v = np.asarray(mesh.vertices, float)
            self.geom[name] = _PartGeom(v, np.asarray(mesh.faces, np.int64), float(np.linalg.norm(v[:, :2], axis=1).max()),
                                        float(v[:, 2].min()))
        self._renderer_cache: dict[tuple, tuple[Layout, Renderer]] = {}
        self._textures = self._table_textures()
        self._protos = self._distractor_prototypes()

    # -- layout ----------------------------------------------------------------------------------

    def _materials(self, rng: np.random.Generator) -> dict[str, Material]:
        out = {}
        for i, name in enumerate(self.kit.order):
            if self.config.colours == "distinct":
                out[name] = Material(DISTINCT[i % len(DISTINCT)], 0.25, 16.0)
            elif rng.random() < 0.7:
                out[name] = _jitter(METALS[rng.integers(len(METALS))], rng)
            else:
                out[name] = _jitter(OTHERS[rng.integers(len(OTHERS))], rng)
        return out

    def _table_textures(self) -> list[np.ndarray]:
        """A few wood-like grain textures (long streaks along one axis, plus speckle), periodic so
        the tiling shows no seams; made once per sampler, layouts pick one with a random offset."""
        trng = np.random.default_rng(np.random.SeedSequence([self.config.seed, 7919]))
        size = 256
        fy = np.fft.fftfreq(size)[:, None]
        fx = np.fft.fftfreq(size)[None, :]
        out = []
        for i in range(4):
            spectrum = np.exp(-(fx / 0.012) ** 2 - (fy / 0.09) ** 2)
            grain = np.real(np.fft.ifft2(np.fft.fft2(trng.standard_normal((size, size))) * spectrum))
            speckle = trng.standard_normal((size, size))
            tex = 1.0 + 0.10 * grain / max(float(grain.std()), 1e-9) + 0.03 * speckle
            tex = np.round(np.clip(tex if i % 2 == 0 else tex.T, 0.6, 1.4), 4)  # rounded: same bytes across FFT builds
            out.append(np.ascontiguousarray(tex, dtype=np.float32))
        return out

    def _table(self, rng: np.random.Generator) -> Table:
        if self.config.lighting == "fixed":
            return Table(z=TABLE_Z, colour=TABLE_COLOURS[0], texture=self._textures[0], texel_m=0.002)
        colour = tuple(float(c) for c in np.clip(np.asarray(TABLE_COLOURS[rng.integers(len(TABLE_COLOURS))])
                                                 * rng.uniform(0.85, 1.15), 0, 1))
        return Table(z=TABLE_Z, colour=colour, texture=self._textures[rng.integers(len(self._textures))],
                     texel_m=float(rng.uniform(0.0015, 0.003)), texture_offset=(float(rng.uniform(0, 1)), float(rng.uniform(0, 1))))

    @staticmethod
    def _distractor_prototypes() -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Unit shapes (vertices, faces) scaled per layout: cheaper than building meshes each time."""
        box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
        cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=32)
        cap = trimesh.creation.capsule(height=1.0, radius=0.5, count=[12, 12])
        cap.apply_transform(geometry.make_T(Rotation.from_euler("y", 90, degrees=True).as_matrix(), [0, 0, 0]))
        return [(name, np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))
                for name, m in (("box", box), ("cylinder", cyl), ("capsule", cap))]

    def _distractor(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random box, cylinder or lying capsule (vertices centred at the origin, faces)."""
        kind, v, f = self._protos[int(rng.integers(len(self._protos)))]
        if kind == "box":
            scale = rng.uniform(0.012, 0.045, 3)
        elif kind == "cylinder":
            r = rng.uniform(0.006, 0.02)
            scale = np.array([r, r, rng.uniform(0.01, 0.05)])
        else:
            r = rng.uniform(0.01, 0.024)
            scale = np.array([rng.uniform(1.5, 3.0) * r, r, r])
        return v * scale, f

    def layout(self, step: int, rng: np.random.Generator) -> Layout:
        kit, cfg = self.kit, self.config
        assembled = kit.order[:step]
        loose = kit.order[step:]
        # The assembly as one footprint in the frame of order[0].
        va = np.concatenate([geometry.transform_points(kit.parts[n].T_root_part, self.geom[n].vertices) for n in assembled])
        items: list[tuple[str, float, float]] = [("__assembly__", float(np.linalg.norm(va[:, :2], axis=1).max()), float(va[:, 2].min()))]
        items += [(n, self.geom[n].radius, self.geom[n].zmin) for n in loose]
        distractors = []
        n_distract = int(rng.integers(cfg.distractors + 1)) if cfg.distractors else 0
        for k in range(n_distract):
            v, f = self._distractor(rng)
            distractors.append((v, f))
            items.append((f"distractor_{k}", float(np.linalg.norm(v[:, :2], axis=1).max()), float(v[:, 2].min())))
        places = self._place([r for _, r, _ in items], rng)
        T_world: dict[str, np.ndarray] = {}
        for (name, _, zmin), (x, y, yaw) in zip(items, places):
            T_world[name] = geometry.make_T(_yaw(yaw), [x, y, TABLE_Z - zmin])
        T_world_part = {n: T_world["__assembly__"] @ kit.parts[n].T_root_part for n in assembled}
        T_world_part.update({n: T_world[n] for n in loose})

        mats = self._materials(rng)
        objects = []
        for name in kit.order:
            g = self.geom[name]
            objects.append(SceneObject(name, kit.order.index(name) + 1, geometry.transform_points(T_world_part[name], g.vertices),
                                       g.faces, mats[name]))
        for k, (v, f) in enumerate(distractors):
            m = _jitter((METALS + OTHERS)[rng.integers(len(METALS) + len(OTHERS))], rng, 0.15)
            objects.append(SceneObject(f"distractor_{k}", 0, geometry.transform_points(T_world[f"distractor_{k}"], v), f, m))
        table = self._table(rng)
        xy = np.array([T[:2, 3] for n, T in T_world_part.items()])
        centre = np.array([*xy.mean(0), TABLE_Z + 0.02])
        return Layout(step, T_world_part, objects, table, centre)

    @staticmethod
    def _place(radii: list[float], rng: np.random.Generator, gap: float = 0.006) -> list[tuple[float, float, float]]:
        """Non-overlapping (x, y, yaw) for discs of the given radii; the first (the assembly) near the centre."""
        area = sum(math.pi * (r + gap) ** 2 for r in radii)
        region = max(0.06, math.sqrt(area / (math.pi * 0.3)))
        for _ in range(50):
            placed: list[tuple[float, float, float]] = []
            ok = True
            for i, r in enumerate(radii):
                lim = region * (0.35 if i == 0 else 1.0)
                for _try in range(300):
                    rho = lim * math.sqrt(rng.random())
                    ang = rng.uniform(0, 2 * math.pi)
                    x, y = rho * math.cos(ang), rho * math.sin(ang)
                    if all(math.hypot(x - px, y - py) >= r + radii[j] + gap for j, (px, py, _) in enumerate(placed)):
                        placed.append((x, y, float(rng.uniform(0, 2 * math.pi))))
                        break
                else:
                    ok = False
                    break
            if ok:
                return placed
            region *= 1.15
        raise RuntimeError("cannot place the parts without overlap")  # pragma: no cover - region grows without bound

    # -- views -----------------------------------------------------------------------------------

    def _lighting(self, rng: np.random.Generator) -> Lighting:
        if self.config.lighting == "fixed":
            e, a, amb, dif = math.radians(60), math.radians(45), 0.35, 0.75
        else:
            e, a = math.radians(rng.uniform(35, 85)), rng.uniform(0, 2 * math.pi)
            amb, dif = rng.uniform(0.15, 0.45), rng.uniform(0.55, 0.95)
        d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        return Lighting(d, float(amb), float(dif), shadows=self.config.shadows)

    def _scene(self, step: int, view: int) -> tuple[Layout, Renderer]:
        cfg = self.config
        key = (step, view if cfg.layout == "view" else -1)
        hit = self._renderer_cache.get(key)
        if hit is None:
            lrng = _rng(cfg.seed, step, view if cfg.layout == "view" else 1 << 30, 0)
            layout = self.layout(step, lrng)
            hit = (layout, Renderer(layout.objects, layout.table))
            self._renderer_cache = {key: hit}  # one layout at a time
        return hit

    def view(self, step: int, view: int) -> SynthView:
        cfg = self.config
        layout, renderer = self._scene(step, view)
        rng = _rng(cfg.seed, step, view, 1)
        look = layout.centre + np.array([*rng.normal(0, 0.01, 2), 0.0])
        T_world_body, T_world_cam = camera_pose(look, rng.uniform(*DISTANCE_RANGE), rng.uniform(*ELEVATION_RANGE),
                                                rng.uniform(0, 360))
        light = self._lighting(rng)
        cam = Camera(self.K, cfg.width, cfg.height, T_world_cam, max_depth=cfg.max_depth_m)
        frame = renderer.render(cam, light)
        nrng = _rng(cfg.seed, step, view, 2)
        if cfg.noise:
            depth = noisy_depth(frame.depth, frame.cos_view, nrng, cfg.noise_model)
            rgb = noisy_rgb(frame.planes, nrng, cfg.noise_model)
        else:
            depth, rgb = frame.depth, clean_rgb(frame.planes)
        index = {n: i for i, n in enumerate(self.kit.order)}
        return SynthView(step, view, rgb, depth, frame.labels, self.K.copy(), T_world_body, T_world_cam,
                         dict(layout.T_world_part), lambda part: renderer.amodal_mask(cam, index[part]), frame.depth)


# ---------------------------------------------------------------------------------------------
# Datasets


def make_writer(folder: Path, kit: Kit, config: SynthConfig):
    if config.format == "6dapose":
        from pvra_viz.datasets.sixdapose import SixDAPoseWriter

        return SixDAPoseWriter(folder, kit, depth_scale=config.resolved_depth_scale, seed=config.seed)
    from pvra_viz.datasets.bop import BopWriter

    return BopWriter(folder, kit, depth_scale=config.resolved_depth_scale, split=config.split)


SYNTH_INFO_FILE = "pvra_synth.json"


def _umask() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # no other portable way to read it
    os.umask(mask)
    return mask


def publish_permissions(folder: Path) -> None:
    """Give a generated tree the permissions the umask allows (temporary files and folders are
    created private, 0600 / 0700; a dataset is meant to be shared)."""
    mask = _umask()
    dmode, fmode = 0o777 & ~mask, 0o666 & ~mask
    os.chmod(folder, dmode)
    for dirpath, dirnames, filenames in os.walk(folder):
        for d in dirnames:
            os.chmod(os.path.join(dirpath, d), dmode)
        for f in filenames:
            os.chmod(os.path.join(dirpath, f), fmode)


def generate_into(kit: Kit, folder: str | Path, config: SynthConfig, progress: bool = True, desc: str = "synth",
                  staged: bool = False) -> dict:
    """Generate the dataset into an (empty) folder. Returns a summary dict.

    ``staged``: the folder is a temporary one that will be moved into place once complete, so
    files are written directly instead of one atomic write each (see ``files.staged_writes``).
    """
    if staged:
        with files.staged_writes():
            return generate_into(kit, folder, config, progress, desc, staged=False)
    from tqdm import tqdm

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sampler = SceneSampler(kit, config)
    writer = make_writer(folder, kit, config)
    total = kit.n_steps * config.views_per_step
    with tqdm(total=total, desc=desc, unit="frame", disable=not progress, leave=False) as bar:
        for step in range(1, kit.n_steps + 1):
            for v in range(config.views_per_step):
                writer.add(step, sampler.view(step, v))
                bar.update(1)
    writer.close()
    summary = {"generator_version": GENERATOR_VERSION, "kit": kit.name, "layout": config.format, "samples": total,
               "steps": kit.n_steps, "config": config.to_json()}
    files.write_json(folder / SYNTH_INFO_FILE, summary)
    publish_permissions(folder)
    return summary


class OutputExistsError(FileExistsError):
    pass


MANIFEST_COMMAND = "synth"  # the manifest .pvra-viz-synth.json lists every file of a generated dataset


def check_replaceable(out: Path) -> None:
    """Raise OutputExistsError unless ``--overwrite`` may replace ``out``: a missing or empty folder,
    or a dataset this generator wrote (pvra_synth.json and the manifest, every file in the tree
    listed in it and unchanged, so a user's file in stage_N/ counts as much as one at the top). Reads only."""
    from pvra_viz import manifest

    if not out.exists():
        return
    if not out.is_dir():
        raise OutputExistsError(f"{out}: exists and is not a folder; nothing was changed")
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return
    refuse = (f"{out}: refusing to overwrite: --overwrite only replaces an empty folder or a dataset that "
              f"pvra-viz synth wrote, and this folder {{why}}. Nothing was changed; choose another --out, "
              f"or move the folder's content away yourself.")
    if SYNTH_INFO_FILE not in entries:
        raise OutputExistsError(refuse.format(why=f"has no {SYNTH_INFO_FILE} (it holds "
                                                  f"{', '.join(entries[:3])}{', ...' if len(entries) > 3 else ''})"))
    try:
        manifest.check_replaceable(out, MANIFEST_COMMAND, "the generator")
    except manifest.OutputDirError as e:
        raise OutputExistsError(refuse.format(why=e.why)) from None


def generate(kit: Kit, out: str | Path, config: SynthConfig, progress: bool = True, overwrite: bool = False) -> dict:
    """Generate into a temporary sibling of ``out``, then move it into place (never a half-written dataset).

    ``out`` must not exist or be empty, unless ``overwrite``: then it may also be a dataset this
    generator wrote (see :func:`check_replaceable`), which is replaced. Anything else is refused
    before anything is written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise OutputExistsError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")
    check_replaceable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        summary = generate_into(kit, tmp, config, progress, staged=True)
        from pvra_viz import manifest

        manifest.record_folder(tmp, MANIFEST_COMMAND, with_times=False)  # what a later --overwrite may replace; no times: same seed, same bytes
        if out.is_dir():
            check_replaceable(out)  # again: generating takes a while, and someone may have written there meanwhile
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, old / "old")
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    summary["out"] = str(out)
    return summary


def with_options(config: SynthConfig, **kw) -> SynthConfig:
    return replace(config, **kw)
