"""Scene geometry: an enclosing room (or a far backdrop) plus random objects, as one triangle soup.

Each object keeps its pose and material so textures can be evaluated in its own frame.
Canonical units (cameras about 1 unit from the target), world z up, floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aacvp_cli.data import meshes
from aacvp_cli.data.cameras import camera_centres
from aacvp_cli.data.textures import TextureBank, random_material

OBJECT_KINDS = ("box", "sphere", "cylinder", "torus", "terrain", "extrusion", "pole", "slab")
OBJECT_WEIGHTS = (0.2, 0.14, 0.13, 0.1, 0.1, 0.13, 0.13, 0.07)
#: Nothing comes closer to a camera centre than this (canonical units).
NEAR = 0.15
#: Objects are anchored at z-depths in this range in front of a camera (canonical units).
REACH = (0.3, 1.6)
#: Share of the rooms that are far backdrops instead (``room``).
OUTDOOR_SHARE = 0.3


@dataclass
class SceneObject:
    """One textured part: ``world_from_object`` rotation and origin, and its material."""

    rotation: np.ndarray
    origin: np.ndarray
    material: dict


@dataclass
class World:
    """Everything the renderer needs: merged mesh, per-triangle object ids, lights, textures."""

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    triangle_object: np.ndarray
    objects: list[SceneObject]
    bank: TextureBank
    light: np.ndarray  # (3,) unit direction towards a distant fill light (no shadows)
    ambient: float
    key_position: np.ndarray | None = None  # (3,) point light inside the room
    key: float = 0.0  # its strength; ambient + fill + key is about 1
    shadows: bool = False  # whether the key light casts shadows
    extras: dict = field(default_factory=dict)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random (3, 3) rotation."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def yaw(angle: float) -> np.ndarray:
    """Rotation about the world z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _shape(rng: np.random.Generator, kind: str, size: float):
    """Unit-frame mesh of ``kind`` and its anisotropic scale, for an object of about ``size``."""
    aspect = np.exp(rng.uniform(-0.6, 0.6, 3))
    if kind == "box":
        return meshes.box(), size * aspect
    if kind == "sphere":
        return meshes.sphere(), 0.5 * size * (aspect if rng.random() < 0.5 else np.ones(3))
    if kind == "cylinder":
        return meshes.cylinder(), size * np.array([0.5 * aspect[0]] * 2 + [aspect[2]])
    if kind == "torus":
        tube = rng.uniform(0.05, 0.4)
        return meshes.torus(tube), 0.5 * size * np.ones(3)
    if kind == "terrain":
        heights = _rough_heights(rng, 48) * rng.uniform(0.05, 0.35)
        return meshes.heightfield(heights), size * np.array([2.0, 2.0, 1.0])
    if kind == "extrusion":
        count = int(rng.integers(5, 40))
        radii = np.exp(rng.uniform(-0.8, 0.0, count)) * 0.5
        return meshes.extrusion(radii), size * aspect
    if kind == "pole":
        radius = rng.uniform(0.003, 0.015)
        return meshes.cylinder(12), np.array([radius, radius, size * rng.uniform(2.0, 6.0)])
    thickness = rng.uniform(0.004, 0.02)
    return meshes.box(), np.array([size * rng.uniform(1, 3), thickness, size * rng.uniform(1, 3)])


def _rough_heights(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth random (n, n) height map in about [-0.5, 0.5] (sum of random waves)."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    heights = np.zeros((n, n))
    for octave in range(4):
        for _ in range(3):
            freq = (2.0**octave) * rng.uniform(0.5, 1.5, 2)
            phase = rng.uniform(0, 2 * np.pi)
            heights += np.sin(2 * np.pi * (freq[0] * u + freq[1] * v) + phase) / 2.0**octave
    return heights / (2.0 * np.abs(heights).max() + 1e-9)


def _clearance(kind, world, origin, axis, centres) -> np.ndarray:
    """Conservative distance from each camera centre to the object (V,)."""
    if kind == "pole":
        # Distance to the axis segment minus a bound on the radius: poles are long but thin.
        start = origin - 0.5 * axis
        t = np.clip((centres - start) @ axis / (axis @ axis), 0, 1)
        closest = start + t[:, None] * axis
        return np.linalg.norm(centres - closest, axis=1) - 0.02
    radius = np.linalg.norm(world - origin, axis=1).max()
    return np.linalg.norm(centres - origin, axis=1) - radius


def _place(rng, kind, vertices, length, centres, anchor, near: float = NEAR):
    """World rotation and origin for an object at ``anchor`` (dropped to the floor for some),
    or None if it would come closer than ``near`` to a camera."""
    floor_kinds = ("box", "cylinder", "extrusion", "pole")
    on_floor = kind == "terrain" or (kind in floor_kinds and rng.random() < 0.4)
    rotation = yaw(rng.uniform(0, 2 * np.pi)) if on_floor else random_rotation(rng)
    origin = anchor.copy()
    world = vertices @ rotation.T + origin
    if on_floor:
        shift = -world[:, 2].min() - (0.02 if kind == "terrain" else 0.0)
        origin[2] += shift
        world[:, 2] += shift
    axis = rotation[:, 2] * length
    if np.any(_clearance(kind, world, origin, axis, centres) < near):
        return None
    return rotation, origin


def frustum_points(rng, centres, cam_from_world, tan_half, count: int,
                   reach: tuple[float, float] = REACH) -> np.ndarray:
    """(count, 3) random points inside the view frusta at ``reach`` units from the cameras
    (z-depth, log-uniform)."""
    view = rng.integers(len(centres), size=count)
    xy = rng.uniform(-0.9, 0.9, (count, 2)) * tan_half
    depth = np.exp(rng.uniform(np.log(reach[0]), np.log(reach[1]), count))
    rays = np.column_stack([xy, np.ones(count)]) * depth[:, None]
    rotation = cam_from_world[view, :3, :3]
    return centres[view] + np.einsum("nji,nj->ni", rotation, rays)


def random_objects(rng, centres, view_points, count: int, near: float = NEAR) -> list[tuple]:
    """``count`` attempts at random objects: list of (world vertices, triangles, SceneObject),
    none closer than ``near`` to a point of ``centres``."""
    parts = []
    for _ in range(count):
        kind = OBJECT_KINDS[rng.choice(len(OBJECT_KINDS), p=OBJECT_WEIGHTS)]
        anchor = view_points[rng.integers(len(view_points))]
        # Near the cameras objects are smaller, so no single one fills the views.
        reach = 0.6 * np.linalg.norm(centres - anchor, axis=1).min()
        size = min(float(np.exp(rng.uniform(np.log(0.05), np.log(0.45)))), max(reach, 0.05))
        (vertices, triangles), scale = _shape(rng, kind, size)
        vertices = vertices * scale
        placed = _place(rng, kind, vertices, scale[2], centres, anchor, near)
        if placed is None:
            continue
        rotation, origin = placed
        obj = SceneObject(rotation, origin, random_material(rng, size))
        parts.append((vertices @ rotation.T + origin, triangles, obj))
    return parts


def room(rng: np.random.Generator, centres: np.ndarray, target: np.ndarray,
         outdoor_share: float = OUTDOOR_SHARE) -> list[tuple]:
    """Six textured walls around the cameras and the target: a room, or (``outdoor_share`` of
    the time) a far backdrop."""
    outdoor = rng.random() < outdoor_share
    far = rng.uniform(3.0, 8.0) if outdoor else 1.0
    low = np.minimum(centres.min(0), target) - rng.uniform(0.3, 1.2, 3) * [far, 1.0, far]
    high = np.maximum(centres.max(0), target) + rng.uniform(0.4, 2.5, 3) * far
    low[1] = min(low[1], centres[:, 1].min() - 0.3)
    low[2] = 0.0
    corners = np.array(
        [[x, y, z] for z in (low[2], high[2]) for y in (low[1], high[1]) for x in (low[0], high[0])]
    )
    faces = ([0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3])
    parts = []
    for order in faces:
        vertices, triangles = meshes.quad(corners[list(order)])
        extent = float(np.ptp(vertices, axis=0).max())
        material = random_material(rng, min(extent, 1.5))
        parts.append((vertices, triangles, SceneObject(np.eye(3), vertices[0], material)))
    return parts


def build_world(rng, cam_from_world, K, size: tuple[int, int], target,
                near: float = NEAR, reach: tuple[float, float] = REACH,
                outdoor_share: float = OUTDOOR_SHARE) -> World:
    """Room plus 12 to 45 object attempts, placed where the cameras look.

    ``cam_from_world`` (V, 4, 4), ``K`` (3, 3), ``size`` = (W, H), ``target`` (3,). Objects
    keep ``near`` from every camera and are anchored at ``reach`` units in front of one;
    ``outdoor_share`` of the rooms are far backdrops (see ``room``).
    """
    width, height = size
    centres = camera_centres(cam_from_world)
    key_position = _key_light(rng, centres, target)
    tan_half = np.array([0.5 * width / K[0, 0], 0.5 * height / K[1, 1]])
    view_points = frustum_points(rng, centres, cam_from_world, tan_half, 256, reach)
    parts = room(rng, centres, target, outdoor_share)
    # Objects keep clear of the key light too, so it never sits inside one.
    keep_clear = np.vstack([centres, key_position])
    parts += random_objects(rng, keep_clear, view_points, int(rng.integers(12, 46)), near)
    light = rng.normal(size=3)
    light[2] = abs(light[2]) + 0.5
    ambient = float(rng.uniform(0.1, 0.35))
    key = float(rng.uniform(0.3, 0.7)) * (1.0 - ambient)
    bank = TextureBank(rng)
    return _assemble(parts, bank, light, ambient, key_position, key, rng.random() < 0.7)


def _assemble(parts: list[tuple], bank: TextureBank, light: np.ndarray, ambient: float,
              key_position: np.ndarray, key: float, shadows: bool) -> World:
    """The ``World`` of ``parts`` (world vertices, triangles, SceneObject) and their lights."""
    vertices, triangles = meshes.merge([(v, t) for v, t, _ in parts])
    normals = np.concatenate([meshes.vertex_normals(v, t) for v, t, _ in parts])
    triangle_object = np.concatenate([np.full(len(t), k) for k, (_, t, _) in enumerate(parts)])
    return World(
        vertices=vertices.astype(np.float32),
        triangles=triangles.astype(np.uint32),
        normals=normals.astype(np.float32),
        triangle_object=triangle_object.astype(np.int32),
        objects=[obj for _, _, obj in parts],
        bank=bank,
        light=(light / np.linalg.norm(light)).astype(np.float32),
        ambient=ambient,
        key_position=np.asarray(key_position).astype(np.float32),
        key=key,
        shadows=bool(shadows),
    )


def _key_light(rng, centres: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A point light above the cameras' region, below the ceiling (which is higher still)."""
    low, high = np.minimum(centres.min(0), target), np.maximum(centres.max(0), target)
    position = rng.uniform(low, high)
    position[2] = centres[:, 2].max() + rng.uniform(0.05, 0.3)
    return position


#: Shapes of the parts of a single captured object (``blob``: a sphere displaced by waves).
PART_KINDS = ("blob", "sphere", "box", "cylinder", "torus", "extrusion")
PART_WEIGHTS = (0.35, 0.15, 0.15, 0.15, 0.08, 0.12)


def _blob(rng: np.random.Generator):
    """A unit sphere mesh displaced radially by a few smooth random waves (a statue-like lump)."""
    vertices, triangles = meshes.sphere(64, 32)
    bumps = np.zeros(len(vertices))
    for _ in range(int(rng.integers(3, 9))):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        frequency = rng.uniform(1.0, 4.0)
        bumps += rng.uniform(0.03, 0.15) * np.sin(
            frequency * np.pi * vertices @ direction + rng.uniform(0, 2 * np.pi))
    return vertices * (1.0 + bumps)[:, None], triangles


def _object_parts(rng: np.random.Generator, radius: float, material_of) -> list[tuple]:
    """One compound object of about ``radius`` around the origin: a body and 1-7 smaller parts
    overlapping it (limbs, handles, columns), each with ``material_of(size)``."""
    parts = []
    for index in range(1 + int(rng.integers(1, 8))):
        kind = PART_KINDS[rng.choice(len(PART_KINDS), p=PART_WEIGHTS)]
        size = radius * (rng.uniform(1.5, 2.1) if index == 0 else rng.uniform(0.4, 1.0))
        if kind == "blob":
            (vertices, triangles) = _blob(rng)
            scale = 0.5 * size * np.exp(rng.uniform(-0.4, 0.4, 3))
        else:
            (vertices, triangles), scale = _shape(rng, kind, size)
        rotation = random_rotation(rng)
        origin = np.zeros(3) if index == 0 else rng.normal(0.0, 0.35 * radius, 3)
        world = (vertices * scale) @ rotation.T + origin
        parts.append((world, triangles, SceneObject(rotation, origin, material_of(size))))
    return parts


def _plaster(rng: np.random.Generator) -> dict:
    """A nearly texture-less material: one light colour with a faint grain (plaster, paint)."""
    material = random_material(rng, 0.1)
    material["kind"] = "flat"
    material["colours"][0] = np.clip(0.55 + 0.4 * rng.random() + rng.normal(0, 0.04, 3), 0, 1)
    material["detail"] = float(rng.uniform(0.0, 0.06))
    return material


def build_object_world(rng, cam_from_world, K, size: tuple[int, int], target) -> World:
    """One compound object at ``target`` filling about half to all of each view, on a black
    background (rays that miss have no depth) or, one time in three, standing on a textured
    floor. Half of the objects are nearly texture-less, like a plaster cast.

    ``cam_from_world`` (V, 4, 4), ``K`` (3, 3), ``size`` = (W, H), ``target`` (3,).
    """
    width, height = size
    centres = camera_centres(cam_from_world)
    distance = float(np.linalg.norm(centres - target, axis=1).min())
    half_view = distance * min(0.5 * width / K[0, 0], 0.5 * height / K[1, 1])
    radius = half_view * rng.uniform(0.55, 0.95)
    if rng.random() < 0.5:
        plaster = _plaster(rng)
        parts = _object_parts(rng, radius, lambda _size: plaster)
    else:
        parts = _object_parts(rng, radius, lambda part: random_material(rng, part))
    parts = [(v + target, t, SceneObject(o.rotation, o.origin + target, o.material))
             for v, t, o in parts]
    if rng.random() < 1.0 / 3.0:
        bottom = min(float(v[:, 2].min()) for v, _, _ in parts)
        extent = 8.0 * radius
        corners = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float) * extent
        corners += [target[0], target[1], bottom]
        vertices, triangles = meshes.quad(corners)
        material = random_material(rng, extent)
        parts.append((vertices, triangles, SceneObject(np.eye(3), vertices[0], material)))
    light = rng.normal(size=3)
    light[2] = abs(light[2]) + 0.5
    ambient = float(rng.uniform(0.05, 0.3))
    towards_key = rng.normal(size=3)
    towards_key[2] = abs(towards_key[2]) + 0.3
    key_position = target + towards_key / np.linalg.norm(towards_key) * rng.uniform(1.0, 2.0)
    bank = TextureBank(rng)
    key = float(rng.uniform(0.3, 0.7)) * (1.0 - ambient)
    return _assemble(parts, bank, light, ambient, key_position, key, rng.random() < 0.7)
