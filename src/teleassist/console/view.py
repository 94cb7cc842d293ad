"""The live 3-D view: meshcat drawing commands for the page, and each frame's node transforms.

The page runs meshcat's own viewer (three.js, from the ``meshcat`` package's bundle). The scene is
sent once per client (robot) and once per trial (objects and overlays) as meshcat's wire format
(msgpack commands, recorded without a meshcat server by
:class:`teleassist.viz.replay.RecordingWindow`, as the static replay does). Then each frame is one
JSON message with a 4×4 matrix per moving node (column-major, three.js's ``Matrix4.fromArray``;
little-endian float32, base64), in the order of :attr:`SceneView.nodes`:

- every visual geometry of the robot and of the objects (``oMg`` with the mesh scale: Talos's
  right-side meshes are mirrored),
- the commanded target of each driven hand (orange sphere; hidden while the clutch is released),
- the stiffness ellipsoid of each driven hand: semi-axes 10 cm · sqrt(100 N/m / k) along K's
  eigenvectors, as in the replay (:func:`teleassist.viz.replay.stiffness_ellipsoid`).
"""

from __future__ import annotations

import json
import os
from typing import Any, Sequence

import numpy as np
import pinocchio as pin

from ..viz.replay import Body, RecordingWindow, _floor_height, _load_body, _robot_body, stiffness_ellipsoid

__all__ = ["SceneView", "robot_commands"]

_TARGET_COLOR = 0xFF8C00
_HAND_COLORS = (0x1F77B4, 0x2CA02C)


def _blobs(window: RecordingWindow) -> list[bytes]:
    """The recorded scene as meshcat msgpack commands, in meshcat's tree order."""
    from meshcat.servers.tree import walk

    out = []
    for node in walk(window.tree):
        out += [node.object] if node.object is not None else []
        out += list(node.properties)
        out += [b for b in (node.transform, node.animation) if b is not None]
    return out


def decimate(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vertices in one cube of side ``cell`` (the mesh's units, here [m]) merge
    into their mean; triangles that collapse are dropped. A live view at software-rendering speed
    does not need Talos's 160 000 triangles."""
    keys = np.floor(np.asarray(vertices, float) / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    merged = np.zeros((counts.size, 3))
    np.add.at(merged, cluster, vertices)
    merged /= counts[:, None]
    f = cluster[np.asarray(faces, np.int64)]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return merged.astype(np.float32), f[np.sort(first)].astype(np.uint32)


def simplify(vertices: np.ndarray, faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Quadric edge-collapse simplification (the optional ``fast-simplification`` package, extra
    ``console``) to about ``count`` triangles; None when the package is not installed."""
    try:
        import fast_simplification
    except ImportError:
        return None
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int32)
    for _ in range(4):  # one pass stops short of the target on some meshes (up to 2x): go on from its result
        if len(f) <= 1.1 * count:
            break
        v, f = fast_simplification.simplify(v, f, target_count=int(count))
        f = np.asarray(f, np.int32)
    return np.asarray(v, np.float32), np.asarray(f, np.uint32)


def _mesh_triangles(mesh_faces: Sequence[int], budget: int, floor: int = 24) -> list[int]:
    """Each mesh's share of a triangle ``budget``: proportional to its own count, at least ``floor``
    (a small part keeps a recognisable shape), never more than it has."""
    n = np.asarray(mesh_faces, float)
    share = np.maximum(np.round(budget * n / max(n.sum(), 1.0)), floor)
    return [int(k) for k in np.minimum(share, n)]


_LITE_CACHE: dict[tuple, tuple[list[bytes], Any]] = {}


def robot_commands(robot: Any, cell: float = 0.0, triangles: int = 0) -> tuple[list[bytes], Body]:
    """The robot's meshes under ``/meshcat/robot`` and the grid at its feet (sent once per client).

    ``triangles`` > 0: the whole robot simplified to about that many triangles (quadric edge
    collapse, :func:`simplify`; made once per robot and process and cached); without the
    ``fast-simplification`` package, or with ``triangles`` 0, ``cell`` [m] > 0 clusters the vertices
    into cubes of that side (or a tenth of a mesh's size where that is smaller, :func:`decimate`);
    both 0 keep the meshes whole."""
    key = (id(robot), float(cell), int(triangles))
    if key in _LITE_CACHE and (cell > 0 or triangles > 0):
        return _LITE_CACHE[key]
    out = _robot_commands(robot, cell, triangles)
    if cell > 0 or triangles > 0:
        _LITE_CACHE[key] = out
    return out


def _robot_commands(robot: Any, cell: float, triangles: int) -> tuple[list[bytes], Body]:
    import meshcat
    import meshcat.geometry as mg

    body = _robot_body(robot, np.atleast_2d(np.asarray(robot.q_default, float)))
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    lighter = cell > 0 or triangles > 0
    _load_body(vis, body, meshes="file" if lighter else "indexed")  # "file": replaced just below
    if lighter:
        from ..viz.replay import _indexed_mesh, _material

        geoms = list(body.geometry_model.geometryObjects)
        meshes = [_indexed_mesh(g) if g.meshPath and os.path.isfile(g.meshPath) else None for g in geoms]
        counts = _mesh_triangles([len(m.faces) if m is not None else 0 for m in meshes], triangles) if triangles > 0 else None
        for i, (g, mesh) in enumerate(zip(geoms, meshes)):
            if mesh is None:
                continue
            light = None
            if counts is not None and counts[i] < len(mesh.faces):
                light = simplify(mesh.vertices, mesh.faces, counts[i])
            if light is None and cell > 0 and len(mesh.faces) > 200:
                # a small part (a finger) keeps its shape: cubes of at most a tenth of its size
                size = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices, float), axis=0)))
                light = decimate(mesh.vertices, mesh.faces, min(cell, max(0.1 * size, 1e-3)))
            if light is None:
                light = (mesh.vertices, mesh.faces)
            vis[f"robot/visuals/{g.name}"].set_object(mg.TriangularMeshGeometry(*light), _material(g))
    from ..viz.replay import ReplayScene

    floor = np.eye(4)
    floor[2, 3] = _floor_height(ReplayScene(t=np.zeros(1), bodies=(body,)))
    vis["/Grid"].set_transform(floor)
    return _blobs(window), body


def _matrix(R: np.ndarray, p: np.ndarray, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R * np.asarray(scale, float)[None, :]
    T[:3, 3] = p
    return T.T.ravel()  # column-major


_SCALES: dict[int, np.ndarray] = {}


def body_scales(body: Body) -> np.ndarray:
    """(G, 3) mesh scales of a body's geometries (cached per geometry model)."""
    key = id(body.geometry_model)
    if key not in _SCALES:
        _SCALES[key] = np.array([np.asarray(g.meshScale, float) for g in body.geometry_model.geometryObjects]).reshape(-1, 3)
    return _SCALES[key]


class SceneView:
    """The page's view of one trial: objects, frames, targets and ellipsoids under ``/meshcat/scene``.

    Args:
        robot_body: the robot's :class:`~teleassist.viz.replay.Body` (from :func:`robot_commands`).
        objects: the trial's ``teleassist.sim`` objects (``build()``, ``name``, ``pose``).
        frames: name -> (4, 4) pose [m] drawn as triads.
        hands: the driven hands (one target and one ellipsoid each).
    """

    def __init__(self, robot_body: Body, objects: Sequence[Any], frames: dict, hands: Sequence[str]) -> None:
        import meshcat
        import meshcat.geometry as mg

        self.robot_body = robot_body
        self.robot_data = robot_body.model.createData()
        self.robot_geometry_data = pin.GeometryData(robot_body.geometry_model)
        self.hands = tuple(hands)
        self.frames = dict(frames)
        window = RecordingWindow()
        vis = meshcat.Visualizer(window=window)
        self.objects = []
        for obj in objects:
            model, geometry_model = obj.build()
            body = Body(f"scene/{obj.name}", model, geometry_model, np.atleast_2d(np.asarray(obj.q0(), float)))
            _load_body(vis, body)
            self.objects.append((body, model.createData(), pin.GeometryData(geometry_model)))
        for name, pose in frames.items():
            vis[f"scene/frames/{name}"].set_object(mg.triad(0.25 if name == "world" else 0.15))
            vis[f"scene/frames/{name}"].set_transform(np.asarray(pose, float))
        for i, hand in enumerate(self.hands):
            vis[f"scene/target/{hand}"].set_object(
                mg.Sphere(0.03), mg.MeshLambertMaterial(color=_TARGET_COLOR, transparent=True, opacity=0.9, depthTest=False, depthWrite=False)
            )
            vis[f"scene/stiffness/{hand}"].set_object(
                mg.Sphere(1.0),
                mg.MeshLambertMaterial(color=_HAND_COLORS[i % 2], transparent=True, opacity=0.35, depthTest=False, depthWrite=False),
            )
        self.commands = _blobs(window)
        self.nodes = [f"/meshcat/robot/visuals/{g.name}" for g in robot_body.geometry_model.geometryObjects]
        for body, _, _ in self.objects:
            self.nodes += [f"/meshcat/{body.name}/visuals/{g.name}" for g in body.geometry_model.geometryObjects]
        self.target_nodes = [f"/meshcat/scene/target/{h}" for h in self.hands]
        self.nodes += self.target_nodes + [f"/meshcat/scene/stiffness/{h}" for h in self.hands]

    @staticmethod
    def _placements(body: Body, data, geometry_data, q: np.ndarray) -> np.ndarray:
        pin.updateGeometryPlacements(body.model, data, body.geometry_model, geometry_data, np.asarray(q, float))
        T = np.array([placement.homogeneous for placement in geometry_data.oMg])  # (G, 4, 4)
        T[:, :3, :3] *= body_scales(body)[:, None, :]
        return T.transpose(0, 2, 1).reshape(-1)  # column-major per node

    def frame(self, snapshot) -> np.ndarray:
        """16 numbers per node of :attr:`nodes` for ``snapshot`` (a
        :class:`~teleassist.console.session.Snapshot`), flat, float32 (sent as its bytes, base64:
        a JSON list of them cost the server ~1 ms of the GIL a frame)."""
        tf = [self._placements(self.robot_body, self.robot_data, self.robot_geometry_data, snapshot.q)]
        for (body, data, geometry_data), q in zip(self.objects, snapshot.objects_q):
            tf.append(self._placements(body, data, geometry_data, q))
        for i in range(len(self.hands)):
            p = snapshot.target[i] if snapshot.target is not None else snapshot.hand_pos[i]
            tf.append(_matrix(np.eye(3), p))
        for i in range(len(self.hands)):
            K = snapshot.stiffness[i]
            if np.all(np.isfinite(K)):
                R, axes = stiffness_ellipsoid(K)
            else:
                R, axes = np.eye(3), np.full(3, 1e-3)
            tf.append(_matrix(R, snapshot.hand_pos[i], axes))
        return np.concatenate(tf).astype("<f4")

    def camera(self, hand_pos: np.ndarray) -> str:
        """The camera (position and orbit target [m], world, z up) as JSON: in front of the robot
        (+x), above, on the side of the driven hands; looking between them and the objects."""
        target = np.asarray(hand_pos, float).reshape(-1, 3).mean(axis=0)
        objects = [np.asarray(pose, float)[:3, 3] for name, pose in self.frames.items() if name != "world"]
        if objects:
            target = 0.5 * target + 0.5 * np.mean(objects, axis=0)
        side = -1.0 if target[1] < -0.05 else 1.0
        position = target + np.array([0.65, 0.4 * side, 0.25])
        return json.dumps({"target": target.round(4).tolist(), "position": position.round(4).tolist()})
