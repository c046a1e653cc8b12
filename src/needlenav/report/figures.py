"""Building blocks of the report figures: surface meshes, class colours, world slices.

Everything here works in world RAS millimetres (CONTRACTS §1); voxel grids are reached
only through :class:`~needlenav.scene.volume.Volume`.

Surface meshes
    Marching cubes (scikit-image, Lewiner et al.) on a lightly Gaussian-smoothed copy of
    the binary mask, at level 0.5, padded by one empty voxel so every surface is closed.
    Decimation is by the marching-cubes ``step_size`` (the grid is walked every ``step``
    voxels), the smallest step that brings the mesh under a face budget: that keeps the
    shape uniform and costs no extra dependency. Vertices go through the volume's affine;
    for an affine with negative determinant (LPS-ordered data) the face winding is
    reversed so that normals still point outwards.

Slices
    An axis-aligned world plane (axial: z fixed, coronal: y fixed, sagittal: x fixed)
    sampled on a regular world grid by nearest-neighbour (labels) or trilinear (images)
    interpolation through the inverse affine, so oblique and flipped volumes show the
    anatomy the right way round. Shown in neurological convention: patient right on the
    right of the axial and coronal views, anterior on the right of the sagittal view.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass

import numpy as np
from PIL import Image
from scipy import ndimage
from skimage.measure import marching_cubes

from ..scene.volume import Volume

# Colours of the thesis's Fig. 3.6b: ventricles blue, thalamus yellow, globus pallidus
# green, blood vessels red; anything else takes the next colour of a fixed palette.
CLASS_COLOURS = (
    ("ventric", "#2f6fde"),
    ("thalam", "#f2c300"),
    ("pallid", "#2ca02c"),
    ("vessel", "#d62728"),
    ("csf", "#d62728"),
)
PALETTE = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#ff7f0e", "#7f7f7f")
BEST_COLOUR = "#ff00c8"  # the chosen path: a colour no obstacle class and no colour scale uses


def class_colours(labels: dict, values) -> dict[int, str]:
    """Label value -> hex colour, by structure name where it is known (see CLASS_COLOURS)."""
    out: dict[int, str] = {}
    spare = iter(PALETTE * 10)
    for value in sorted(int(v) for v in values):
        name = str(labels.get(str(value), "")).lower()
        colour = next((c for key, c in CLASS_COLOURS if key in name), None)
        out[value] = colour or next(spare)
    return out


def hex_to_rgb(colour: str) -> np.ndarray:
    """'#rrggbb' -> ndarray(3) floats in [0, 1]."""
    colour = colour.lstrip("#")
    return np.array([int(colour[i:i + 2], 16) for i in (0, 2, 4)], dtype=float) / 255.0


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in world mm: ``vertices`` ndarray(V,3) float32, ``faces`` ndarray(F,3) int32,
    ``normals`` ndarray(V,3) float32 (outward, unit), ``step`` the marching-cubes step used."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    step: int


def surface_mesh(mask: np.ndarray, affine: np.ndarray, max_faces: int = 60000,
                 smooth_sigma_vox: float = 0.8, max_step: int = 8) -> Mesh | None:
    """Closed surface of a binary mask (see the module docstring); None for an empty mask.

    ``mask``: bool ndarray(I,J,K) on the grid of ``affine`` (ndarray(4,4), voxel -> world).
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return None
    # crop to the mask's bounding box (plus margin): marching cubes cost follows the grid size
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - 3, 0)
    hi = np.minimum(idx.max(axis=0) + 4, mask.shape)
    crop = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    field = np.pad(crop.astype(np.float32), 2)
    if smooth_sigma_vox > 0:
        field = ndimage.gaussian_filter(field, smooth_sigma_vox)
    level = 0.5 if field.max() > 0.5 else 0.5 * float(field.max())  # thin structures survive smoothing
    result = None
    for step in range(1, max_step + 1):
        if min(field.shape) <= 2 * step:
            break
        verts, faces, normals, _ = marching_cubes(field, level=level, step_size=step,
                                                  allow_degenerate=False)
        result = (verts, faces, normals, step)
        if len(faces) <= max_faces:
            break
    if result is None or len(result[1]) == 0:
        return None
    verts, faces, normals, step = result
    ijk = verts - 2 + lo  # undo padding and crop
    vol = Volume(np.zeros((1, 1, 1)), affine)
    world = vol.voxel_to_world(ijk)
    linear = np.asarray(affine, dtype=float)[:3, :3]
    # marching cubes' normals point down the gradient of the field, i.e. outwards in index space
    world_normals = normals @ np.linalg.inv(linear)  # covectors transform with the inverse transpose
    world_normals /= np.maximum(np.linalg.norm(world_normals, axis=1, keepdims=True), 1e-12)
    faces = faces.astype(np.int32)
    if np.linalg.det(linear) < 0:
        faces = faces[:, ::-1]
    return Mesh(world.astype(np.float32), np.ascontiguousarray(faces), world_normals.astype(np.float32), step)


def patch_within(mesh: Mesh, centre: np.ndarray, radius_mm: float, lift_mm: float = 0.4) -> Mesh | None:
    """The faces of ``mesh`` whose three vertices lie within ``radius_mm`` of ``centre``,
    lifted ``lift_mm`` along the normals so that the patch is drawn above the surface."""
    d = np.linalg.norm(mesh.vertices - np.asarray(centre, dtype=np.float32), axis=1)
    keep_faces = mesh.faces[np.all(d[mesh.faces] <= radius_mm, axis=1)]
    if len(keep_faces) == 0:
        return None
    used, inverse = np.unique(keep_faces, return_inverse=True)
    verts = mesh.vertices[used] + lift_mm * mesh.normals[used]
    return Mesh(verts.astype(np.float32), inverse.reshape(-1, 3).astype(np.int32), mesh.normals[used], mesh.step)


# ----------------------------------------------------------------------------- slices

# plane name -> (fixed world axis, horizontal world axis, vertical world axis)
PLANES = {"axial": (2, 0, 1), "coronal": (1, 0, 2), "sagittal": (0, 1, 2)}
AXIS_NAMES = ("x (R) mm", "y (A) mm", "z (S) mm")


@dataclass(frozen=True, eq=False)
class WorldSlice:
    """A plane sampled on a regular world grid.

    ``values`` ndarray(V,H): row v, column h is the world point with horizontal coordinate
    ``h0 + h*spacing`` and vertical coordinate ``v0 + v*spacing`` (rows go up).
    """

    plane: str
    fixed_mm: float
    h0: float
    v0: float
    spacing: float
    values: np.ndarray


def world_bounds(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) ndarray(3): the world box spanned by the voxel centres."""
    corners = np.array([[i, j, k] for i in (0, volume.shape[0] - 1) for j in (0, volume.shape[1] - 1)
                        for k in (0, volume.shape[2] - 1)], dtype=float)
    world = volume.voxel_to_world(corners)
    return world.min(axis=0), world.max(axis=0)


def slice_grid(volume: Volume, plane: str, fixed_mm: float, max_pixels: int = 256,
               bounds: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, float, float, float, tuple]:
    """World points ndarray(V,H,3) of a plane over ``bounds`` (default: the volume's box),
    at the finest voxel size but at most ``max_pixels`` per side."""
    lo, hi = bounds if bounds is not None else world_bounds(volume)
    fixed, ha, va = PLANES[plane]
    spacing = max(float(volume.voxel_sizes.min()),
                  float(max(hi[ha] - lo[ha], hi[va] - lo[va])) / max_pixels)
    nh = int(np.floor((hi[ha] - lo[ha]) / spacing)) + 1
    nv = int(np.floor((hi[va] - lo[va]) / spacing)) + 1
    hs = lo[ha] + spacing * np.arange(nh)
    vs = lo[va] + spacing * np.arange(nv)
    pts = np.zeros((nv, nh, 3))
    pts[..., fixed] = fixed_mm
    pts[..., ha] = hs[None, :]
    pts[..., va] = vs[:, None]
    return pts, float(lo[ha]), float(lo[va]), spacing, (nv, nh)


def sample_slice(volume: Volume, plane: str, fixed_mm: float, *, order: int,
                 max_pixels: int = 256, bounds=None, outside: float = 0.0) -> WorldSlice:
    """Sample ``volume`` on a world plane; ``order`` 0 for labels, 1 for intensities."""
    pts, h0, v0, spacing, shape = slice_grid(volume, plane, fixed_mm, max_pixels, bounds)
    ijk = volume.world_to_voxel(pts.reshape(-1, 3))
    data = np.asarray(volume.data)
    if order == 0:
        values = ndimage.map_coordinates(data, ijk.T, order=0, mode="constant", cval=outside, prefilter=False)
    else:
        values = ndimage.map_coordinates(data.astype(np.float32), ijk.T, order=1, mode="constant",
                                         cval=outside, prefilter=False)
    return WorldSlice(plane, float(fixed_mm), h0, v0, spacing, values.reshape(shape))


def compose_rgb(background: np.ndarray | None, labels: np.ndarray | None, colours: dict[int, str],
                brain: np.ndarray | None = None, alpha: float = 0.55) -> np.ndarray:
    """uint8 ndarray(V,H,3): a grey background with label classes blended in their colours.

    ``background`` is scaled by its 1st-99th percentiles inside the image; without one the
    brain mask (if any) is shown mid-grey on black.
    """
    shape = next(a.shape for a in (background, labels, brain) if a is not None)
    if background is not None:
        bg = np.asarray(background, dtype=float)
        positive = bg[bg > 0]
        lo, hi = (np.percentile(positive, [1, 99]) if positive.size else (0.0, 1.0))
        grey = np.clip((bg - lo) / max(hi - lo, 1e-9), 0, 1)
    elif brain is not None:
        grey = np.where(brain, 0.45, 0.08)
    else:
        grey = np.full(shape, 0.3)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    if labels is not None:
        for value, colour in colours.items():
            where = labels == value
            if where.any():
                rgb[where] = (1 - alpha) * rgb[where] + alpha * hex_to_rgb(colour)
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def png_data_uri(rgb: np.ndarray, flip_rows: bool = True) -> str:
    """A ``data:image/png;base64,...`` URI of an RGB array (rows flipped so that row 0 is at the bottom)."""
    img = Image.fromarray(np.ascontiguousarray(rgb[::-1] if flip_rows else rgb))
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
