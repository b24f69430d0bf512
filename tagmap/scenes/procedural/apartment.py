"""``generate_apartment``: rooms, doors, the walk order, furniture and the one mesh, from a seed."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tagmap.errors import InputError
from tagmap.scenes.procedural.catalogue import (
    CHAIR,
    FLOOR_PALETTE,
    OFFICE_CHAIR,
    ROLE_PALETTES,
    ROOM_FURNITURE,
    WALL_PALETTE,
    WINDOW,
    Spec,
)
from tagmap.scenes.procedural.geometry import (
    CAMERA_HEIGHT_M,
    CAMERA_HEIGHT_RANGE_M,
    DOOR_HEIGHT_RANGE_M,
    DOOR_WIDTH_M,
    MAX_ORBIT_M,
    WALL_INWARD,
    WALL_THICKNESS_M,
    Box,
)
from tagmap.scenes.procedural.layout import (
    MAX_ROOMS,
    ROOM_CLASS_ORDER,
    Apartment,
    Door,
    Furniture,
    Room,
    _grid_cells,
    _room_names,
    _shared_wall,
)
from tagmap.scenes.procedural.materials import MaterialTable, MeshBuilder
from tagmap.scenes.procedural.placement import _chair_sides, _exterior_sides, _place, _Placer, _wall_geometry
from tagmap.scenes.procedural.walk import _walk

HEIGHTS_STREAM = 2201  # the second seed word of vary_heights' random stream

# --- generation -------------------------------------------------------------------------------


def generate_apartment(
    seed: int = 0,
    n_rooms: int = 4,
    room_classes: Sequence[str] | None = None,
    extra_door_probability: float = 0.35,
    max_orbit_m: float = MAX_ORBIT_M,
    vary_heights: bool = False,
) -> Apartment:
    """A seeded apartment of ``n_rooms`` (1..10) rooms with doors, furniture and one mesh.

    The same arguments always give the same apartment (numpy ``default_rng(seed)``).
    ``room_classes`` overrides the room tags (default: the first rooms of ``ROOM_CLASS_ORDER``,
    shuffled onto the grid by the seed). ``max_orbit_m`` caps the semi-axes of the walk's
    look-around orbit in each room (larger: the camera circles the room's middle instead of
    standing in it; furniture is placed around the walk, so it changes the layout too).
    ``vary_heights`` draws the walk's camera height (1.1-1.8 m) and every door's height
    (1.95-2.2 m) from the seed, from a random stream of their own: the layout, furniture and
    materials stay those of the same seed without it (fixed 1.5 m camera, 2.1 m doors).
    """
    if not 1 <= int(n_rooms) <= MAX_ROOMS:
        raise InputError(f"--rooms {n_rooms}: an apartment has 1 to {MAX_ROOMS} rooms; pick a count in that range")
    n_rooms = int(n_rooms)
    rng = np.random.default_rng(seed)
    classes = list(room_classes) if room_classes is not None else list(ROOM_CLASS_ORDER[:n_rooms])
    if len(classes) != n_rooms:
        raise InputError(f"room_classes has {len(classes)} entries for {n_rooms} rooms; give one class per room")
    unknown = [c for c in classes if c not in ROOM_FURNITURE]
    if unknown:
        raise InputError(f"unknown room class {unknown[0]!r}; use one of {sorted(ROOM_FURNITURE)}")
    classes = [classes[i] for i in rng.permutation(n_rooms)]
    names = _room_names(classes)
    height = float(round(rng.uniform(2.5, 2.8), 3))

    cells = _grid_cells(n_rooms)
    n_rows = max(r for r, _ in cells) + 1
    n_cols = max(c for _, c in cells) + 1
    col_widths = np.round(rng.uniform(3.2, 4.8, size=n_cols), 2)
    row_depths = np.round(rng.uniform(3.2, 4.6, size=n_rows), 2)
    col_x = np.concatenate([[0.0], np.cumsum(col_widths)])
    row_y = np.concatenate([[0.0], np.cumsum(row_depths)])
    half_t = WALL_THICKNESS_M / 2
    rooms: list[Room] = []
    for i, (r, c) in enumerate(cells):
        box = (
            round(float(col_x[c] + half_t), 6),
            round(float(row_y[r] + half_t), 6),
            0.0,
            round(float(col_x[c + 1] - half_t), 6),
            round(float(row_y[r + 1] - half_t), 6),
            height,
        )
        rooms.append(Room(i, names[i], classes[i], box, (r, c), instance_id=i + 1))

    # Doors: between consecutive rooms of the walk (snake order) and some other neighbours.
    order = list(range(n_rooms))
    doors: list[Door] = []
    doors_between: dict[tuple[int, int], Door] = {}

    def add_door(a: int, b: int) -> None:
        shared = _shared_wall(rooms[a], rooms[b])
        if shared is None:
            return
        axis, coord, lo, hi = shared
        centre = float(rng.uniform(lo + 0.35 + DOOR_WIDTH_M / 2, hi - 0.35 - DOOR_WIDTH_M / 2))
        door = Door(a, b, axis, coord, centre - DOOR_WIDTH_M / 2, centre + DOOR_WIDTH_M / 2)
        doors.append(door)
        doors_between[(a, b)] = doors_between[(b, a)] = door

    for a, b in zip(order[:-1], order[1:]):
        add_door(a, b)
    for a in range(n_rooms):
        for b in range(a + 2, n_rooms):
            shared = (a, b) not in doors_between and _shared_wall(rooms[a], rooms[b]) is not None
            if shared and rng.random() < extra_door_probability:
                add_door(a, b)
    missing = [(a, b) for a, b in zip(order[:-1], order[1:]) if (a, b) not in doors_between]
    if missing:  # cannot happen with the grid layout; guard the walk's assumption
        raise RuntimeError(f"rooms {missing[0]} of the walk share no wall")

    walk = _walk(rooms, order, doors_between, max_orbit_m)
    camera_height = CAMERA_HEIGHT_M
    if vary_heights:
        heights_rng = np.random.default_rng([int(seed), HEIGHTS_STREAM])
        camera_height = float(round(heights_rng.uniform(*CAMERA_HEIGHT_RANGE_M), 3))
        for door in doors:
            door.height = float(round(heights_rng.uniform(*DOOR_HEIGHT_RANGE_M), 3))

    materials = MaterialTable()
    mesh = MeshBuilder()
    _build_room_structure(rooms, doors, materials, mesh, rng)

    furniture: list[Furniture] = []

    def install(spec: Spec, parts: list[tuple[Box, str]], room: Room, placer: _Placer) -> Furniture:
        """Add a placed piece to the mesh with the next instance id and mark its box taken."""
        item = _add_furniture(spec, parts, n_rooms + 1 + len(furniture), room, materials, mesh, rng)
        furniture.append(item)
        placer.occupied.append(item.box)
        return item

    for room in rooms:
        exterior = _exterior_sides(room, rooms)
        placer = _Placer(room, doors, walk[:, :2], rng)
        specs = list(ROOM_FURNITURE[room.class_name])
        if exterior and rng.random() < 0.85:
            specs.append(WINDOW)
        for spec in specs:
            if rng.random() >= spec.probability:
                continue
            placed = _place(placer, spec, exterior)
            if placed is None:
                continue
            parts, inward = placed
            item = install(spec, parts, room, placer)
            for child in spec.on_top:
                child_parts = placer.place_on_top(child, item.box, inward)
                if child_parts is not None:
                    install(child, child_parts, room, placer)
            for side, offset in _chair_sides(spec.chairs, item.box):
                chair_parts = placer.place_facing(CHAIR, item.box, side, offset)
                if chair_parts is not None:
                    install(CHAIR, chair_parts, room, placer)
            if spec.class_name in ("office desk",):
                desk_chair_parts = _desk_chair_parts(placer, item, inward)
                if desk_chair_parts is not None:
                    install(OFFICE_CHAIR, desk_chair_parts, room, placer)

    vertices, triangles, tri_instance, tri_material = mesh.arrays()
    lights = np.array([[*r.centre_xy, height - 0.3] for r in rooms])
    return Apartment(
        seed=int(seed),
        height=height,
        rooms=rooms,
        doors=doors,
        furniture=furniture,
        walk_order=order,
        walk_xy_yaw=walk,
        vertices=vertices,
        triangles=triangles,
        triangle_instance=tri_instance,
        triangle_material=tri_material,
        materials=materials,
        lights=lights,
        camera_height=camera_height,
    )


def _desk_chair_parts(placer: _Placer, desk: Furniture, inward: np.ndarray) -> list[tuple[Box, str]] | None:
    """Where the office chair of ``desk`` goes (its parts), or None where it does not fit."""
    # The side of the desk that faces the room: inward (0,1) -> chair on the +y side, facing -y.
    side = {(0.0, 1.0): 2, (-1.0, 0.0): 3, (0.0, -1.0): 0, (1.0, 0.0): 1}[(float(inward[0]), float(inward[1]))]
    return placer.place_facing(OFFICE_CHAIR, desk.box, side, 0.0)


def _add_furniture(
    spec: Spec,
    parts: list[tuple[Box, str]],
    instance_id: int,
    room: Room,
    materials: MaterialTable,
    mesh: MeshBuilder,
    rng: np.random.Generator,
) -> Furniture:
    main = materials.add(spec.palette, rng)
    role_material: dict[str, int] = {"main": main}
    world_parts: list[tuple[Box, int]] = []
    for box, role in parts:
        if role not in role_material:
            role_material[role] = materials.add(ROLE_PALETTES[role], rng)
        mid = role_material[role]
        mesh.box(box, instance_id, mid)
        world_parts.append((box, mid))
    return Furniture(instance_id, spec.class_name, room.name, world_parts)


def _build_room_structure(
    rooms: list[Room], doors: list[Door], materials: MaterialTable, mesh: MeshBuilder, rng: np.random.Generator
) -> None:
    """Floor, ceiling, walls with door openings, jambs and thresholds of every room; all
    triangles face the room interior and carry the room's region instance id."""
    t_half = WALL_THICKNESS_M / 2
    for room in rooms:
        rid = room.instance_id
        x0, y0, _, x1, y1, h = room.box
        floor = materials.add(FLOOR_PALETTE.get(room.class_name, "wood_floor"), rng)
        wall_palette = WALL_PALETTE.get(room.class_name) or str(
            rng.choice(["wallpaper_spots", "wallpaper_stripes", "plaster"])
        )
        wall = materials.add(wall_palette, rng)
        ceiling = materials.add("ceiling", rng)
        jamb = materials.add("wood", rng)
        mesh.quad((x0, y0, 0), (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, 1), rid, floor)
        mesh.quad((x0, y0, h), (x1 - x0, 0, 0), (0, y1 - y0, 0), (0, 0, -1), rid, ceiling)
        for side in range(4):
            origin, length = _wall_geometry(room, side)
            inward = WALL_INWARD[side]
            along = np.array([inward[1], -inward[0]])
            # Door openings on this wall, as intervals of the along-wall coordinate.
            openings = []
            for door in doors:
                if room.index not in (door.room_a, door.room_b):
                    continue
                wall_axis = 1 if side in (0, 2) else 0  # wall perpendicular to y for sides 0/2
                if door.axis != wall_axis:
                    continue
                wall_coord = origin[1] if wall_axis == 1 else origin[0]
                if abs(door.wall_coord - wall_coord) > WALL_THICKNESS_M:
                    continue
                # along-wall coordinate of the door interval
                a0 = (
                    np.dot(np.array([door.lo, wall_coord]) - origin, along)
                    if wall_axis == 1
                    else np.dot(np.array([wall_coord, door.lo]) - origin, along)
                )
                a1 = (
                    np.dot(np.array([door.hi, wall_coord]) - origin, along)
                    if wall_axis == 1
                    else np.dot(np.array([wall_coord, door.hi]) - origin, along)
                )
                openings.append((min(a0, a1), max(a0, a1), door.height))
            openings.sort()
            o3 = np.array([origin[0], origin[1], 0.0])
            a3 = np.array([along[0], along[1], 0.0])
            n3 = np.array([inward[0], inward[1], 0.0])
            cursor = 0.0
            for lo, hi, dh in openings:
                mesh.quad(o3 + cursor * a3, (lo - cursor) * a3, (0, 0, h), n3, rid, wall)
                mesh.quad(o3 + lo * a3 + np.array([0, 0, dh]), (hi - lo) * a3, (0, 0, h - dh), n3, rid, wall)
                # Jambs (half the wall thickness on this room's side), lintel and threshold.
                back = -t_half * n3
                mesh.quad(o3 + lo * a3, back, (0, 0, dh), a3, rid, jamb)
                mesh.quad(o3 + hi * a3, back, (0, 0, dh), -a3, rid, jamb)
                mesh.quad(o3 + lo * a3 + np.array([0, 0, dh]), (hi - lo) * a3, back, (0, 0, -1), rid, jamb)
                mesh.quad(o3 + lo * a3, (hi - lo) * a3, back, (0, 0, 1), rid, floor)
                cursor = hi
            mesh.quad(o3 + cursor * a3, (length - cursor) * a3, (0, 0, h), n3, rid, wall)
