"""Procedural textures and materials for the scenes, generated with numpy from the scene's rng.

Vision (visual odometry, plane and object recognition) needs features at every scale, so walls,
floor, ceiling and furniture get *multi-scale feature noise* (:func:`feature_noise`): a smooth
base of summed value-noise octaves plus sharp-edged blobs at four scales, periodic so a texture
tiles without seams. A 1024-texel tile spanning 3 m gives about 3 mm per texel on walls and
floor; FAST finds hundreds of corners per 10k pixels on it from 1 to 6 m.

How MuJoCo 4.0.1 maps textures (checked by rendering; the scene tests rely on it):

* plane geoms, 2D texture, ``texuniform=True``: one tile spans ``2 / texrepeat`` metres.
* box geoms, 2D texture, ``texuniform=False``: every face shows ``texrepeat`` tiles stretched over
  the face; the first count runs along y on the +-x faces and along x on the +-y and +-z faces,
  the second along z on the +-x and +-y faces and along y on the +-z faces. So a wall of length L
  and height H gets ``texrepeat = (L / tile, H / tile)`` and its two big faces are uniform.
  (``texuniform=True`` on a box gives streaks, hence the ``False`` here.)
* box geoms, cube texture (data = six square faces stacked vertically, order +x, -x, +y, -y,
  +z, -z), ``texuniform=False``: each face image covers its whole face. ``CUBE_FACE_AXES`` gives
  which box axis a face image's rows and columns run along (used to paint the box's
  checkerboard in box coordinates).

Memory stays small: one 1024^2 RGB tile per surface kind (3 MB), reused by every geom of that
kind through per-geom materials (materials cost nothing), and 256^2 cube faces for small
objects, which keeps Mesa's software renderer fast.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# face index -> (row axis, row sign, col axis, col sign): texel (row, col) of face image f lies at
# box-local coordinate  axis_row = sign_row * h_row * (1 - 2 a),  axis_col = sign_col * h_col *
# (1 - 2 b)  with a = (row + 0.5) / W, b = (col + 0.5) / W, and the face's own axis at +-h.
# e.g. face 0 (+x): row 0 is at y = +hy, column 0 at z = +hz.
CUBE_FACE_NORMALS: tuple[tuple[int, int], ...] = ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1))
CUBE_FACE_AXES: tuple[tuple[int, int, int, int], ...] = (
    (1, +1, 2, +1),  # +x: rows y from +hy down, cols z from +hz down
    (1, +1, 2, -1),  # -x: rows y from +hy, cols z from -hz up
    (2, -1, 0, -1),  # +y: rows z from -hz up, cols x from -hx up
    (2, +1, 0, -1),  # -y: rows z from +hz down, cols x from -hx up
    (1, +1, 0, -1),  # +z: rows y from +hy down, cols x from -hx up
    (1, +1, 0, +1),  # -z: rows y from +hy down, cols x from +hx down
)


def cube_face_coords(face: int, half: tuple[float, float, float], n: int) -> np.ndarray:
    """Box-local coordinates (n, n, 3) of the texel centres of cube face ``face``."""
    ra, rs, ca, cs = CUBE_FACE_AXES[face]
    na, ns = CUBE_FACE_NORMALS[face]
    t = (np.arange(n) + 0.5) / n
    out = np.zeros((n, n, 3))
    out[..., na] = ns * half[na]
    out[..., ra] = (rs * half[ra] * (1.0 - 2.0 * t))[:, None]
    out[..., ca] = (cs * half[ca] * (1.0 - 2.0 * t))[None, :]
    return out


def _interp_axis(n_cells: int, n_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = (np.arange(n_px, dtype=np.float32) + 0.5) * (n_cells / n_px)
    i0 = np.floor(t).astype(np.int64)
    f = t - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no lattice creases
    return i0 % n_cells, (i0 + 1) % n_cells, f.astype(np.float32)


def value_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cells: tuple[int, ...],
    slope: float = 0.7,
) -> np.ndarray:
    """Periodic multi-octave value noise, float32 ``shape``, zero mean and unit std.

    ``cells``: lattice cells across the texture per octave (coarse to fine); octave amplitude
    falls as ``cells ** -slope`` (0 = white, 1 = pink-ish).
    """
    h, w = shape
    acc = np.zeros(shape, np.float32)
    for c in cells:
        cy = max(1, int(round(c * h / w)))
        grid = rng.random((cy, c), dtype=np.float32) - 0.5
        x0, x1, fx = _interp_axis(c, w)
        y0, y1, fy = _interp_axis(cy, h)
        rows = grid[:, x0] * (1.0 - fx) + grid[:, x1] * fx  # (cy, w)
        acc += (rows[y0] * (1.0 - fy)[:, None] + rows[y1] * fy[:, None]) * np.float32(c**-slope)
    acc -= acc.mean()
    acc /= acc.std() + 1e-9
    return acc


def feature_noise(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Granite-like multi-scale noise in [0, 1]: a smooth base plus sharp-edged blobs.

    Smooth value noise alone has no corners for a feature detector (FAST finds none on it), so
    four layers of blobs (``tanh`` of band-limited noise: sharp edges) at lattice sizes from
    1/6 of the tile down to about 5 texels are added: on a 3 m, 1024-texel tile that is
    features from about 50 cm to 1.5 cm, visible to a 640-pixel camera from 1 to 6 m.
    """
    w = shape[1]
    acc = 0.3 * value_noise(rng, shape, (2, 4, 8, 16), 0.5)
    for c in (6, 20, 64, 200):
        c = min(c, max(2, w // 5))
        acc += np.tanh(3.0 * value_noise(rng, shape, (c, 2 * c), 0.5))
    acc -= acc.mean()
    acc /= acc.std() + 1e-9
    return acc


def noise_rgb(
    rng: np.random.Generator,
    shape: tuple[int, int],
    dark: tuple[float, float, float],
    light: tuple[float, float, float],
    contrast: float = 0.22,
) -> np.ndarray:
    """An RGB uint8 image of :func:`feature_noise` between colours ``dark`` and ``light``."""
    v = np.clip(feature_noise(rng, shape) * contrast + 0.5, 0.0, 1.0)[..., None]
    d = np.asarray(dark, np.float32)
    l_ = np.asarray(light, np.float32)
    rgb = d + (l_ - d) * v
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


@dataclass(frozen=True)
class Palette:
    dark: tuple[float, float, float]
    light: tuple[float, float, float]
    contrast: float = 0.22


PALETTES: dict[str, Palette] = {
    "floor": Palette((0.30, 0.29, 0.27), (0.72, 0.70, 0.66), 0.24),
    "wall": Palette((0.45, 0.43, 0.38), (0.88, 0.86, 0.80), 0.24),
    "ceiling": Palette((0.55, 0.56, 0.58), (0.90, 0.91, 0.92), 0.22),
    "wood": Palette((0.30, 0.18, 0.09), (0.68, 0.48, 0.30), 0.26),
    "door": Palette((0.32, 0.24, 0.18), (0.72, 0.60, 0.46), 0.24),
    "concrete": Palette((0.50, 0.46, 0.30), (0.92, 0.86, 0.60), 0.24),
    "obstacle": Palette((0.15, 0.25, 0.40), (0.55, 0.70, 0.85), 0.28),
    "obstacle2": Palette((0.40, 0.22, 0.12), (0.85, 0.62, 0.40), 0.28),
    "cardboard": Palette((0.50, 0.36, 0.20), (0.78, 0.62, 0.42), 0.20),
}


class Materials:
    """Creates textures and materials in one spec, lazily and once per key (deterministic order)."""

    TILE_M = 3.0  # metres per 2D tile on walls, floor, ceiling
    TILE_PX = 1024
    TILE_PX_BY_KIND = {"ceiling": 512, "door": 512, "wood": 512}  # far away or small tiles
    CUBE_PX = 256

    def __init__(self, spec: mujoco.MjSpec, rng: np.random.Generator):
        self.spec = spec
        self.rng = rng
        self._textures: set[str] = set()
        self._materials: set[str] = set()

    # textures -------------------------------------------------------------------------------
    def tile_texture(self, kind: str, px: int | None = None) -> str:
        name = f"tex_{kind}"
        if name not in self._textures:
            px = px or self.TILE_PX_BY_KIND.get(kind, self.TILE_PX)
            p = PALETTES[kind]
            img = noise_rgb(self.rng, (px, px), p.dark, p.light, p.contrast)
            self.add_texture_data(name, mujoco.mjtTexture.mjTEXTURE_2D, img)
        return name

    def cube_texture(self, kind: str, px: int | None = None) -> str:
        name = f"texcube_{kind}"
        if name not in self._textures:
            px = px or self.CUBE_PX
            p = PALETTES[kind]
            img = noise_rgb(self.rng, (6 * px, px), p.dark, p.light, p.contrast)
            self.add_texture_data(name, mujoco.mjtTexture.mjTEXTURE_CUBE, img)
        return name

    def add_texture_data(self, name: str, ttype: mujoco.mjtTexture, img: np.ndarray) -> str:
        """Add an RGB uint8 image (H, W, 3) as a texture (cube: H = 6 W, faces stacked)."""
        img = np.ascontiguousarray(img, dtype=np.uint8)
        t = self.spec.add_texture(
            name=name, type=ttype, width=img.shape[1], height=img.shape[0], nchannel=3
        )
        t.data = img.tobytes()
        self._textures.add(name)
        return name

    # materials ------------------------------------------------------------------------------
    def _material(self, name: str, texture: str, texrepeat, texuniform: bool, **kw) -> str:
        if name not in self._materials:
            m = self.spec.add_material(
                name=name,
                texrepeat=list(texrepeat),
                texuniform=texuniform,
                specular=kw.get("specular", 0.08),
                shininess=kw.get("shininess", 0.1),
                reflectance=0.0,
            )
            m.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
            self._materials.add(name)
        return name

    def plane(self, kind: str, tile_m: float | None = None) -> str:
        """Material for a plane geom: uniform texel size, one tile per ``tile_m`` metres."""
        tile_m = tile_m or self.TILE_M
        tex = self.tile_texture(kind)
        rep = 2.0 / tile_m
        return self._material(f"mat_{kind}_plane", tex, (rep, rep), True)

    def box_faces(self, kind: str, u_len: float, v_len: float, tile_m: float | None = None) -> str:
        """Material for a box whose important faces are ``u_len`` x ``v_len`` (see module doc)."""
        tile_m = tile_m or self.TILE_M
        tex = self.tile_texture(kind)
        rep = (round(u_len / tile_m, 4), round(v_len / tile_m, 4))
        return self._material(f"mat_{kind}_{rep[0]:.4f}_{rep[1]:.4f}", tex, rep, False)

    def cube(self, kind: str) -> str:
        """Material with a cube noise texture (small boxes, cylinders)."""
        tex = self.cube_texture(kind)
        return self._material(f"mat_{kind}_cube", tex, (1.0, 1.0), False)

    def custom_cube(self, name: str, img: np.ndarray, **kw) -> str:
        tex = self.add_texture_data(f"texcube_{name}", mujoco.mjtTexture.mjTEXTURE_CUBE, img)
        return self._material(f"mat_{name}", tex, (1.0, 1.0), False, **kw)
