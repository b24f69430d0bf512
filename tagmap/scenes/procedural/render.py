"""Texturing and rendering: world-anchored procedural textures, open3d raycasting, the scene folder."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from tagmap.errors import InputError
from tagmap.raycast import raycasting_scene
from tagmap.scenes.procedural.apartment import generate_apartment
from tagmap.scenes.procedural.geometry import MAX_ORBIT_M
from tagmap.scenes.procedural.layout import GENERATOR_VERSION, Apartment
from tagmap.scenes.procedural.materials import PATTERN_PLANKS, PATTERN_SPOTS, PATTERN_STRIPES, PATTERN_TILES
from tagmap.scenes.procedural.walk import walkthrough_poses
from tagmap.scenes.scene_folder import (
    MESH_FILE,
    SCENE_PARAMS_FILE,
    check_replaceable_output,
    frame_record,
    rendering_into,
    write_cameras_json,
    write_generated_marker,
    write_instances_json,
    write_rendered_view,
)
from tagmap.viewpoints import Intrinsics

# --- texturing and rendering ------------------------------------------------------------------


_NOISE_SIZE = 256  # small enough to stay in cache; periods of 256 cells are far beyond a room
_NOISE_MASK = _NOISE_SIZE - 1
# A fixed lattice of random values (seeded constant, part of the generator's definition).
_NOISE_TABLE = np.random.default_rng(20240917).random((_NOISE_SIZE, _NOISE_SIZE), dtype=np.float32)
_NOISE_FLAT = _NOISE_TABLE.ravel()


def _lattice(iu: np.ndarray, iv: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """Pseudo-random value in [0, 1) per integer lattice point and salt (table lookup)."""
    flat = ((iv + salt * 151) & _NOISE_MASK) * _NOISE_SIZE + ((iu + salt * 73) & _NOISE_MASK)
    return np.take(_NOISE_FLAT, flat)


def _value_noise(u: np.ndarray, v: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """2D value noise in [0, 1] with smooth (quintic) interpolation."""
    fu, fv = np.floor(u), np.floor(v)
    su, sv = u - fu, v - fv
    su = su * su * su * (su * (su * 6 - 15) + 10)
    sv = sv * sv * sv * (sv * (sv * 6 - 15) + 10)
    col0 = (fu.astype(np.int32) + salt * 73) & _NOISE_MASK
    row0 = ((fv.astype(np.int32) + salt * 151) & _NOISE_MASK) * _NOISE_SIZE
    col1 = (col0 + 1) & _NOISE_MASK
    row1 = (row0 + _NOISE_SIZE) & (_NOISE_SIZE * _NOISE_SIZE - 1)
    n00 = np.take(_NOISE_FLAT, row0 + col0)
    n10 = np.take(_NOISE_FLAT, row0 + col1)
    n01 = np.take(_NOISE_FLAT, row1 + col0)
    n11 = np.take(_NOISE_FLAT, row1 + col1)
    return (n00 + (n10 - n00) * su) * (1 - sv) + (n01 + (n11 - n01) * su) * sv


def _fbm(u: np.ndarray, v: np.ndarray, salt: np.ndarray, footprint: np.ndarray, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise around 0.5, band-limited to the pixel footprint.

    ``footprint``: size of a pixel on the surface in noise units. An octave whose cells are
    under about two pixels fades out (to its mean), so textures do not alias: the same surface
    point looks the same from near and far, which keeps SIFT features repeatable.
    """
    total = np.zeros_like(u)
    amplitude, norm, cell = 1.0, 0.0, 1.0
    for k in range(octaves):
        fade = np.clip(cell / (2.0 * footprint) - 1.0, 0.0, 1.0).astype(np.float32)
        total += np.float32(amplitude) * fade * (_value_noise(u, v, salt + 7 * k) - np.float32(0.5))
        norm += amplitude
        u = u * np.float32(2.03) + np.float32(17.1)
        v = v * np.float32(2.03) + np.float32(31.7)
        cell /= 2.03
        amplitude *= 0.72
    return np.float32(0.5) + total * np.float32(2.2 / norm)


def _edge(frac: np.ndarray, width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage in [0, 1] of the line occupying [0, ``width``) of every cell, box-filtered over
    a pixel of ``footprint`` centred at ``frac`` (all in cell units), so edges do not alias."""
    fp = np.clip(footprint, np.float32(1e-4), np.float32(1.0))
    lo, hi = frac - fp / 2, frac + fp / 2
    cover = np.clip(np.minimum(hi, width) - np.maximum(lo, 0.0), 0.0, None)
    cover += np.clip(np.minimum(hi, 1.0 + width) - np.maximum(lo, 1.0), 0.0, None)
    return np.clip(cover / fp, 0.0, 1.0)


def shade_hits(
    points: np.ndarray, normals: np.ndarray, material_ids: np.ndarray, apartment: Apartment, footprint_m: np.ndarray
) -> np.ndarray:
    """Colours (N, 3 float32 in [0, 1]) of surface points: world-anchored procedural texture
    (evaluated at the 3D point, band-limited to ``footprint_m``, the pixel's size on the surface
    in metres) times view-independent Lambert shading."""
    mats = apartment.materials.arrays()
    p = points.astype(np.float32)
    nrm = normals.astype(np.float32)
    axis = np.argmax(np.abs(nrm), axis=1)  # the plane's normal axis: texture coordinates are the other two
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    w = p[np.arange(len(p)), axis]
    fp_m = footprint_m.astype(np.float32)
    pattern = mats["pattern"][material_ids]
    freq = mats["frequency"][material_ids]
    scale = np.maximum(mats["scale"][material_ids], np.float32(1e-3))
    offset = mats["offset"][material_ids]
    salt = material_ids.astype(np.int32) * 131
    # The plane's own coordinate shifts the noise continuously, so parallel faces of one
    # material differ while each surface point keeps one colour from every view.
    uu = u * freq + offset[:, 0] + w * np.float32(0.731)
    vv = v * freq + offset[:, 1] + w * np.float32(0.519)
    noise = _fbm(uu, vv, salt, fp_m * freq, octaves=5)
    mix = noise.copy()
    # Pattern layers, each computed only on the points of materials that use it.
    sel = np.flatnonzero(pattern == PATTERN_PLANKS)
    if sel.size:
        # Boards run along u, one row of boards per ``scale`` of v, staggered seams every 1.2 m.
        su_, sv_, sc, sa, fp = u[sel], v[sel], scale[sel], salt[sel], fp_m[sel]
        row = np.floor(sv_ / sc)
        row_i = row.astype(np.int32)
        zero = np.zeros_like(row_i)
        along = (su_ + _lattice(row_i, zero, sa + 5) * np.float32(1.2)) / np.float32(1.2)
        board = np.floor(along)
        jitter = _lattice(row_i, board.astype(np.int32), sa + 1)
        grain = _fbm(uu[sel] * 0.25, vv[sel] * 4.0, sa + 3, fp * freq[sel] * 4.0, octaves=3)
        seam = np.maximum(_edge(sv_ / sc - row, 0.06, fp / sc), _edge(along - board, 0.01, fp / 1.2))
        value = 0.25 + 0.45 * jitter + 0.5 * (grain - 0.5) + 0.35 * (noise[sel] - 0.5)
        mix[sel] = value * (1 - seam) + seam
    sel = np.flatnonzero(pattern == PATTERN_TILES)
    if sel.size:
        su_, sv_, sc, fp = u[sel] / scale[sel], v[sel] / scale[sel], scale[sel], fp_m[sel] / scale[sel]
        cu, cv = np.floor(su_), np.floor(sv_)
        jitter = _lattice(cu.astype(np.int32), cv.astype(np.int32), salt[sel] + 1)
        grout = np.maximum(_edge(su_ - cu, 0.05, fp), _edge(sv_ - cv, 0.05, fp))
        value = 0.15 + 0.45 * jitter + 0.6 * (noise[sel] - 0.5)
        mix[sel] = value * (1 - grout) + 0.95 * grout
    sel = np.flatnonzero(pattern == PATTERN_SPOTS)
    if sel.size:
        blobs = _fbm(uu[sel] * 1.7 + 5.0, vv[sel] * 1.7 + 9.0, salt[sel] + 11, fp_m[sel] * freq[sel] * 1.7, octaves=3)
        spot = np.clip((blobs - 0.5) * 6.0, 0.0, 1.0)
        mix[sel] = 0.15 + 0.55 * spot + 0.45 * (noise[sel] - 0.5)
    sel = np.flatnonzero(pattern == PATTERN_STRIPES)
    if sel.size:
        sc = scale[sel]
        stripe_coord = np.where(axis[sel] == 2, p[sel, 0], u[sel]) / sc  # vertical stripes on walls
        cell = np.floor(stripe_coord)
        jitter = _lattice(cell.astype(np.int32), np.zeros_like(cell, dtype=np.int32), salt[sel] + 1)
        band = _edge(stripe_coord - cell, 0.5, fp_m[sel] / sc)
        mix[sel] = 0.2 + 0.35 * band + 0.25 * jitter + 0.5 * (noise[sel] - 0.5)
    mix = np.clip(mix, 0.0, 1.0)[:, None]
    albedo = mats["colour_a"][material_ids] * (1 - mix) + mats["colour_b"][material_ids] * mix

    # Lambert from one point light per room (no shadows), plus ambient; view-independent.
    diffuse = np.zeros(len(p), dtype=np.float32)
    for light in apartment.lights.astype(np.float32):  # a few lights, vectorised over points
        to_light = light[None, :] - p
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        cos = np.einsum("ij,ij->i", to_light, nrm) / np.sqrt(np.maximum(dist2, 1e-6))
        diffuse += np.clip(cos, 0.0, None) / (1.0 + dist2 / np.float32(2.2**2))
    light_level = 0.35 + 0.9 * np.clip(diffuse, 0.0, 1.2)
    return np.clip(albedo * light_level[:, None], 0.0, 1.0)


def default_intrinsics(width: int, height: int, hfov_deg: float = 80.0) -> Intrinsics:
    """Pinhole intrinsics with horizontal field of view ``hfov_deg``, square pixels, centred."""
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(fx, fx, width / 2.0, height / 2.0, int(width), int(height))


class Renderer:
    """Raycasts an apartment's mesh into RGB (supersampled), depth and instance ids."""

    def __init__(self, apartment: Apartment, intrinsics: Intrinsics, supersample: int = 1) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.apartment = apartment
        self.intrinsics = intrinsics
        self.supersample = int(supersample)
        self.scene = raycasting_scene(apartment.vertices, apartment.triangles)
        self.centre_dirs = self._camera_dirs(1)
        self.sample_dirs = self._camera_dirs(self.supersample) if self.supersample > 1 else self.centre_dirs

    def _camera_dirs(self, s: int) -> np.ndarray:
        """Camera-frame ray directions with z = 1 (so t_hit is the z depth), (H*s, W*s, 3)."""
        K = self.intrinsics
        u = (np.arange(K.width * s) + 0.5) / s  # COLMAP convention: pixel centres at i + 0.5
        v = (np.arange(K.height * s) + 0.5) / s
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu)], axis=-1)

    def _cast(self, dirs_cam: np.ndarray, T_world_cam: np.ndarray) -> dict[str, np.ndarray]:
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = dirs_cam.reshape(-1, 3) @ R.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], axis=1).astype(np.float32)
        hits = self.scene.cast_rays(self.o3d.core.Tensor(rays))
        out = {k: hits[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_normals")}
        out["origin"], out["dirs"] = t, d
        return out

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3), depth in metres float32 (H, W, 0 = no hit), instance ids uint16.

        Depth and instance ids come from the ray through each pixel centre; colour is the mean
        of ``supersample``^2 rays per pixel (the centre ray when ``supersample`` is 1).
        """
        K = self.intrinsics
        centre = self._cast(self.centre_dirs, T_world_cam)
        hit = np.isfinite(centre["t_hit"])
        depth = np.where(hit, centre["t_hit"], 0.0).astype(np.float32).reshape(K.height, K.width)
        tri = np.where(hit, centre["primitive_ids"], 0).astype(np.int64)
        labels = np.where(hit, self.apartment.triangle_instance[tri], 0).astype(np.uint16).reshape(K.height, K.width)

        s = self.supersample
        sample = centre if s == 1 else self._cast(self.sample_dirs, T_world_cam)
        shit = np.isfinite(sample["t_hit"])
        colour = np.zeros((len(shit), 3), dtype=np.float32)
        idx = np.flatnonzero(shit)
        dirs = sample["dirs"][idx]
        t_hit = sample["t_hit"][idx].astype(np.float64)
        points = sample["origin"][None, :] + dirs * t_hit[:, None]
        normals = sample["primitive_normals"][idx].astype(np.float64)
        # Face the normal towards the ray's origin (all surfaces are one-sided towards rooms).
        dot = np.einsum("ij,ij->i", normals, dirs)
        normals = np.where((dot > 0)[:, None], -normals, normals)
        # Size of a (sub)pixel on the surface: z-depth / focal, stretched at grazing angles.
        cos = np.abs(dot) / np.linalg.norm(dirs, axis=1)
        footprint = t_hit / (K.fx * s) / np.maximum(cos, 0.2)
        tri_s = sample["primitive_ids"][idx].astype(np.int64)
        colour[idx] = shade_hits(points, normals, self.apartment.triangle_material[tri_s], self.apartment, footprint)
        colour = colour.reshape(K.height, s, K.width, s, 3).mean(axis=(1, 3))
        rgb = np.clip(np.round(colour * 255.0), 0, 255).astype(np.uint8)
        return rgb, depth, labels


def write_mesh_ply(apartment: Apartment, path: str | os.PathLike) -> None:
    """The whole scene mesh as PLY (metres, world frame), per-vertex albedo colour and normals."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(apartment.vertices)
    mesh.triangles = o3d.utility.Vector3iVector(apartment.triangles)
    colours = apartment.materials.arrays()["colour_a"]
    vertex_colour = np.zeros((len(apartment.vertices), 3))
    vertex_colour[apartment.triangles.reshape(-1)] = np.repeat(colours[apartment.triangle_material], 3, axis=0)
    mesh.vertex_colors = o3d.utility.Vector3dVector(vertex_colour)
    mesh.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False):
        raise OSError(f"{path}: open3d could not write the mesh")


def _prepare_output(out_dir: Path) -> None:
    check_replaceable_output(out_dir, "generate-scene")


def render_walkthrough(
    apartment: Apartment,
    out_dir: str | os.PathLike,
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    fx: float | None = None,
    fy: float | None = None,
    hfov_deg: float = 80.0,
    supersample: int = 1,
    progress: bool = True,
) -> Path:
    """Render ``n_frames`` along the apartment's walk and write the scene folder ``out_dir``.

    Frames are spread evenly along the walk, so fewer frames mean larger steps between them:
    for pycolmap SfM use about 15 frames per room up to 4 rooms (60 for 4 rooms: every frame
    registered on seeds 0-4) and 20 beyond, with the scene's intrinsics given to SfM; the
    labels tagger and the evaluation need no overlap.

    Everything is rendered into a temporary sibling folder that replaces ``out_dir`` at the end
    (an existing scene folder there is replaced; any other non-empty folder is refused), so a
    crash never leaves a half-written scene. Returns ``out_dir``.
    """
    from tqdm import tqdm

    if n_frames < 1:
        raise InputError(f"--frames {n_frames}: render at least one frame")
    if width < 16 or height < 16:
        raise InputError(f"--width-px/--height-px {width}x{height}: images must be at least 16x16 pixels")
    out_dir = Path(out_dir)
    _prepare_output(out_dir)
    intrinsics = default_intrinsics(width, height, hfov_deg)
    if fx is not None or fy is not None:
        fx_ = float(fx if fx is not None else fy)  # type: ignore[arg-type]  # one of them is given
        fy_ = float(fy if fy is not None else fx_)
        intrinsics = Intrinsics(fx_, fy_, width / 2.0, height / 2.0, int(width), int(height))
    poses = walkthrough_poses(apartment, n_frames)
    renderer = Renderer(apartment, intrinsics, supersample=supersample)

    with rendering_into(out_dir, normal_permissions=True) as tmp:  # not 0700 like mkdtemp
        records = []
        for i in tqdm(range(n_frames), desc="render", unit="frame", disable=not progress, file=None):
            frame_id = f"{i:06d}"
            rgb, depth_m, labels = renderer.render(poses[i])
            write_rendered_view(tmp, frame_id, rgb, depth_m, labels)
            records.append(frame_record(frame_id, poses[i], intrinsics))
        write_cameras_json(tmp, records, depth_scale=1000.0, world_up=(0.0, 0.0, 1.0))
        write_instances_json(tmp, apartment.instances(), apartment.scene_rooms())
        write_mesh_ply(apartment, tmp / MESH_FILE)
        params = {
            "format": "tagmap-procedural-apartment",
            "generator_version": GENERATOR_VERSION,
            "seed": apartment.seed,
            "n_rooms": len(apartment.rooms),
            "rooms": [r.name for r in apartment.rooms],
            "walk_order": [apartment.rooms[i].name for i in apartment.walk_order],
            "n_frames": int(n_frames),
            "width": int(width),
            "height": int(height),
            "fx": intrinsics.fx,
            "fy": intrinsics.fy,
            "hfov_deg": hfov_deg,
            "supersample": int(supersample),
            "camera_height_m": apartment.camera_height,
            "door_heights_m": [d.height for d in apartment.doors],
            "ceiling_height_m": apartment.height,
            "n_triangles": int(len(apartment.triangles)),
            "n_instances": len(apartment.rooms) + len(apartment.furniture),
        }
        (tmp / SCENE_PARAMS_FILE).write_text(json.dumps(params, indent=1) + "\n")
        write_generated_marker(tmp, "generate-scene", seed=apartment.seed)
    return out_dir


def generate_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    n_rooms: int = 4,
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    progress: bool = True,
    max_orbit_m: float | None = None,
    vary_heights: bool = False,
    **render_options,
) -> Path:
    """``generate_apartment`` + ``render_walkthrough``: one call for the CLI, the demo and tests
    (``max_orbit_m``, ``vary_heights``: ``generate_apartment``'s, None = its default)."""
    apartment = generate_apartment(
        seed=seed,
        n_rooms=n_rooms,
        max_orbit_m=MAX_ORBIT_M if max_orbit_m is None else max_orbit_m,
        vary_heights=vary_heights,
    )
    return render_walkthrough(
        apartment, out_dir, n_frames=n_frames, width=width, height=height, progress=progress, **render_options
    )
