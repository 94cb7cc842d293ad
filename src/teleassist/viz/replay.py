"""Meshcat views of a run: a self-contained static HTML replay, and an opt-in live view.

The static replay never starts a meshcat server. Meshcat's own ``Visualizer`` is driven with an
in-process window (:class:`RecordingWindow`) that keeps the scene tree the way meshcat's server does
(``meshcat.servers.tree``) and turns it into one HTML file with three.js inlined (meshcat's
``main.min.js``; the drawing commands as base64 msgpack, meshcat's own wire format).
Nothing in the file is loaded from the network.

What the replay draws (world frame, z up, metres):

- the robot's visual meshes (visual model only; Pinocchio's ``MeshcatVisualizer`` loads them; by
  default sent as indexed triangles, about 3x smaller than the STL files, ``meshes="file"`` embeds
  the files as they are),
- the objects of the scene (valve wheel and handle turning with the valve angle, the box),
- the scene frames as triads (world, object frames),
- the planned hand path of each hand (coloured line) and the executed path (grey line),
- one stiffness ellipsoid per hand: for the logged stiffness ``K = V diag(k_i) V^T`` [N/m] the
  ellipsoid ``{dx : dx^T K dx = k_ref r_ref^2}``, i.e. semi-axes ``r_ref sqrt(k_ref / k_i)`` along the
  eigenvectors: the displacements at which the hand's spring stores the same energy. Large along
  compliant directions, small along stiff ones (``k_ref = 100 N/m``, ``r_ref = 10 cm``; semi-axes
  clamped to [4 mm, 40 cm]),
- the operator's command target of each hand (sphere), hidden while the link is down or when the
  operator sends nothing.

The ellipsoids, the command targets and the planned paths are overlays: drawn without depth test,
so the robot and the valve never hide them.

Every animated node gets one clip with a position, a quaternion and a scale track: Talos's right-side
meshes are mirrored (``meshScale = (1, -1, 1)``), and a rotation alone cannot carry that.

Open the replay at a given time (paused) with ``replay.html#t=3.5`` (or ``?t=3.5``).
"""

from __future__ import annotations

import html as _html
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from teleassist.errors import InputError
from teleassist.viz import logdata

__all__ = [
    "Body",
    "ReplayScene",
    "RecordingWindow",
    "scene_from_log",
    "build_animation",
    "render_html",
    "static_html",
    "LiveViewer",
    "stiffness_ellipsoid",
    "K_REF",
    "R_REF",
]

K_REF = 100.0  # [N/m] stiffness drawn as a sphere of radius R_REF
R_REF = 0.10  # [m]
_AXIS_MIN, _AXIS_MAX = 0.004, 0.4  # [m] clamp of the drawn semi-axes (zero/huge stiffness)

_HAND_COLORS = (0x1F77B4, 0x2CA02C, 0x9467BD, 0x8C564B)  # one per hand: left blue, right green, ...
_COMMAND_COLOR = 0xFF8C00
_EXECUTED_COLOR = 0x555555


# --------------------------------------------------------------------------------------------------
# What to draw: an adapter between a run's log and the viewer.


@dataclass(frozen=True)
class Body:
    """A kinematic tree drawn from its visual geometry: the robot, or one object of the scene.

    ``q (N, model.nq)`` is its configuration at each logged time; ``root`` the meshcat path.
    """

    name: str
    model: pin.Model
    geometry_model: pin.GeometryModel
    q: np.ndarray


@dataclass(frozen=True)
class ReplayScene:
    """Everything a replay shows, as arrays over the logged times ``t (N,)`` [s].

    Positions are in the world frame [m]. Optional overlays are ``None`` when the run has no data:
    ``hand_pos (N, H, 3)``, ``stiffness (N, H, 3, 3)`` [N/m] (NaN for a hand the controller does not
    drive: that hand gets no ellipsoid), ``command_pos (N, H, 3)`` (NaN where the operator sent
    nothing), ``link_up (N,)`` bool, ``planned_path (M, H, 3)`` (NaN rows skipped), ``frames`` a mapping
    name -> pose ``(4, 4)`` or ``(N, 4, 4)`` (homogeneous, world).
    """

    t: np.ndarray
    bodies: tuple[Body, ...]
    hand_names: tuple[str, ...] = ()
    hand_pos: np.ndarray | None = None
    stiffness: np.ndarray | None = None
    command_pos: np.ndarray | None = None
    link_up: np.ndarray | None = None
    planned_path: np.ndarray | None = None
    frames: Mapping[str, np.ndarray] = field(default_factory=dict)
    title: str = "teleassist replay"
    #: a task with options: their names, the option planned with ``option (N,)`` (index) and the
    #: posterior ``option_p (N, n)``: shown in the legend as the replay plays
    option_names: tuple[str, ...] = ()
    option: np.ndarray | None = None
    option_p: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size < 1 or not np.all(np.isfinite(t)):
            raise InputError("replay: 't' must be a non-empty 1-D array of finite times [s]")
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise InputError("replay: 't' must be non-decreasing")
        n = t.size
        for body in self.bodies:
            if body.q.shape != (n, body.model.nq):
                raise InputError(
                    f"replay: body '{body.name}': q has shape {body.q.shape}, expected ({n}, {body.model.nq})"
                )
            if not np.all(np.isfinite(body.q)):
                raise InputError(f"replay: body '{body.name}': q contains NaN or inf")
        h = len(self.hand_names)
        for name, shape in (("hand_pos", (n, h, 3)), ("stiffness", (n, h, 3, 3)), ("command_pos", (n, h, 3))):
            value = getattr(self, name)
            if value is not None and value.shape != shape:
                raise InputError(f"replay: '{name}' has shape {value.shape}, expected {shape}")
            if value is not None and np.any(np.isinf(value)):
                raise InputError(f"replay: '{name}' contains inf")
        if self.hand_pos is not None and not np.all(np.isfinite(self.hand_pos)):
            raise InputError("replay: 'hand_pos' contains NaN")
        if self.link_up is not None and self.link_up.shape != (n,):
            raise InputError(f"replay: 'link_up' has shape {self.link_up.shape}, expected ({n},)")
        if self.planned_path is not None and (self.planned_path.ndim != 3 or self.planned_path.shape[1:] != (h, 3)):
            raise InputError(f"replay: 'planned_path' has shape {self.planned_path.shape}, expected (M, {h}, 3)")


def _robot_body(robot: Any, q: np.ndarray) -> Body:
    """Body for a ``teleassist.robot.Robot`` or a ``(model, visual_model)`` pair."""
    if isinstance(robot, tuple):
        model, visual_model = robot
        name = getattr(model, "name", "robot") or "robot"
    else:
        model = robot.model
        visual_model = robot.visual_model() if callable(robot.visual_model) else robot.visual_model
        name = robot.name
    if q.ndim != 2 or q.shape[1] != model.nq:
        raise InputError(f"replay: log array 'q' has shape {q.shape}, expected (N, {model.nq}) for robot '{name}'")
    return Body("robot", model, visual_model, q)


def _object_configuration(obj: Any, model: pin.Model, log: Any, n: int) -> np.ndarray:
    """Configuration ``(n, model.nq)`` of a scene object over the log, from the first array present:
    ``<name>_q`` (n, nq); ``<name>_angle`` (n,) (a valve, e.g. ``valve_angle``); ``<name>_position``
    (n, 3) with ``<name>_quaternion`` (n, 4) (x, y, z, w) (a free body, e.g. the box); else its
    initial configuration ``obj.q0()`` held still."""
    name = obj.name
    q = None if log is None else logdata.get(log, f"{name}_q")
    if q is None and log is not None and model.nq == 1:
        q = logdata.get(log, f"{name}_angle")
        if q is not None:
            q = np.asarray(q, float).reshape(-1, 1)
    if q is None and log is not None and model.nq == 7:
        pos, quat = logdata.get(log, f"{name}_position"), logdata.get(log, f"{name}_quaternion")
        if pos is not None and quat is not None:
            q = np.concatenate([np.asarray(pos, float).reshape(n, 3), np.asarray(quat, float).reshape(n, 4)], axis=1)
    if q is None:
        return np.broadcast_to(np.asarray(obj.q0(), float), (n, model.nq)).copy()
    q = np.asarray(q, float)
    if q.shape != (n, model.nq):
        raise InputError(f"replay: object '{name}': logged configuration has shape {q.shape}, expected ({n}, {model.nq})")
    return q


def _object_bodies(objects: Sequence[Any], log: Any, n: int) -> list[Body]:
    """Bodies of the scene objects (``teleassist.sim`` objects: ``.build()``, ``.q0()``, ``.name``)."""
    bodies = []
    for obj in objects:
        if isinstance(obj, Body):
            bodies.append(obj)
            continue
        model, geometry_model = obj.build()
        bodies.append(Body(obj.name, model, geometry_model, _object_configuration(obj, model, log, n)))
    return bodies


def _per_hand(log: Any, value: np.ndarray | None, hands: Sequence[str], name: str) -> np.ndarray | None:
    """A controller array over all hands (NaN for hands it does not cover)."""
    if value is None:
        return None
    value = np.asarray(value, float)
    if value.ndim < 2:
        raise InputError(f"replay: log array '{name}' has shape {value.shape}, expected (N, hands, ...)")
    index = logdata.controlled_hands(log, hands, value.shape[1], name)
    return logdata.expand_to_hands(value, index, len(hands))


def scene_from_log(log: Any, robot: Any = None, objects: Sequence[Any] | None = None) -> ReplayScene:
    """Build the :class:`ReplayScene` of a run.

    ``log``: a ``teleassist.sim.Log`` or a mapping of arrays with at least ``t (N,)`` [s] and
    ``q (N, nq)``; optional ``hand_pos (N, H, 3)``, ``cmd_pos (N, H, 3)`` (the operator's command),
    ``link_up (N,)``, and the controller's ``stiffness (N, h, 3, 3)`` and ``plan_target`` (or
    ``plan_mean``) ``(N, h, 3)`` (the plan's mean hand position at each tick) for the ``h`` hands it
    drives (see :mod:`teleassist.viz.logdata`). ``robot``: a ``teleassist.robot.Robot`` or
    ``(model, visual_model)``; by default ``load_robot`` of the header's ``robot``. ``objects``:
    ``teleassist.sim`` objects (``Valve``, ``BimanualBox``) or :class:`Body` instances; by default
    rebuilt from the header's ``objects`` specs with ``teleassist.sim.objects.object_from_spec``.
    Object motion: see :func:`_object_configuration`.
    """
    header = logdata.header_of(log)
    t = logdata.get(log, "t")
    q = logdata.get(log, "q")
    if t is None or q is None:
        raise InputError("replay: the log needs arrays 't' (N,) [s] and 'q' (N, nq)")
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.shape[0] != t.shape[0]:
        raise InputError(f"replay: log 'q' has {q.shape[0]} rows but 't' has {t.shape[0]}")
    if robot is None:
        robot_name = header.get("robot")
        if isinstance(robot_name, Mapping):
            robot_name = robot_name.get("name")
        if not robot_name:
            raise InputError("replay: no robot given and the log header names none (field 'robot')")
        from teleassist.robot import load_robot

        robot = load_robot(robot_name)
    bodies = [_robot_body(robot, q)]
    if objects is None:
        world_spec = header.get("world") if isinstance(header.get("world"), Mapping) else {}
        specs = header.get("objects") or world_spec.get("objects") or []
        if specs:
            from teleassist.sim.objects import object_from_spec

            objects = [object_from_spec(spec) for spec in specs]
        else:
            objects = []
    bodies += _object_bodies(objects, log, t.size)

    hand_pos = logdata.get(log, "hand_pos")
    n_hands = hand_pos.shape[1] if hand_pos is not None and hand_pos.ndim == 3 else len(getattr(robot, "hands", ()))
    hands = logdata.hand_names(log, n_hands, robot)
    stiffness = _per_hand(log, logdata.get(log, "stiffness"), hands, "stiffness")
    planned = _per_hand(log, logdata.get_any(log, "plan_mean"), hands, "plan_target")
    command_pos = logdata.get_any(log, "command_pos")
    target = logdata.get(log, "operator_target")  # (N, 3h): where the command sends the hands (indexed/rate devices)
    if target is not None and target.ndim == 2 and target.shape[1] % 3 == 0 and hand_pos is not None:
        h = target.shape[1] // 3
        shown = np.full(hand_pos.shape, np.nan)
        for j, i in enumerate(logdata.controlled_hands(log, hands, h, "operator_target")):
            shown[:, i] = target[:, 3 * j : 3 * j + 3]
        command_pos = shown  # NaN where there is no input (link down or clutch released)
    link_up = logdata.get(log, "link_up")
    # Scene frames: the world and each object's frame (its pose in the scene, as the TP-GMM sees it).
    frames = {"world": np.eye(4)}
    for obj in objects:
        pose = getattr(obj, "pose", None)
        if isinstance(pose, pin.SE3):
            frames[obj.name] = pose.homogeneous
    title = " ".join(str(header[k]) for k in ("task", "mode") if header.get(k))
    option, option_p = logdata.get(log, "option"), logdata.get(log, "option_p")
    names = tuple(header.get("options") or ())
    if option is None or option_p is None or option_p.ndim != 2 or option_p.shape[1] != len(names):
        option = option_p = None
        names = ()
    return ReplayScene(
        option_names=names,
        option=None if option is None else np.asarray(option, float).reshape(-1),
        option_p=None if option_p is None else np.asarray(option_p, float),
        t=t,
        bodies=tuple(bodies),
        hand_names=hands,
        hand_pos=None if hand_pos is None else np.asarray(hand_pos, float),
        stiffness=stiffness,
        command_pos=None if command_pos is None else np.asarray(command_pos, float),
        link_up=None if link_up is None else np.asarray(link_up).astype(bool).reshape(-1),
        planned_path=planned,
        frames=frames,
        title=f"teleassist replay: {title}" if title else "teleassist replay",
    )


# --------------------------------------------------------------------------------------------------
# Drawing: static objects, then one animation.


def stiffness_ellipsoid(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``R (3, 3)`` (det +1) and semi-axes ``a (3,)`` [m] of the drawn ellipsoid of ``K`` [N/m].

    ``K = R diag(k) R^T``, ``a_i = R_REF sqrt(K_REF / k_i)``, clamped to [4 mm, 40 cm].
    """
    K = 0.5 * (np.asarray(K, float) + np.asarray(K, float).T)
    k, R = np.linalg.eigh(K)
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    with np.errstate(divide="ignore"):
        a = R_REF * np.sqrt(K_REF / np.maximum(k, 1e-12))
    return R, np.clip(a, _AXIS_MIN, _AXIS_MAX)


def _sample_indices(t: np.ndarray, fps: float) -> np.ndarray:
    """Log rows shown at each animation frame ``f`` (time ``t[0] + f / fps``), nearest earlier row."""
    n_frames = int(math.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    times = t[0] + np.arange(n_frames) / fps
    return np.clip(np.searchsorted(t, times + 1e-9, side="right") - 1, 0, t.size - 1)


def _quaternion_xyzw(R: np.ndarray) -> list[float]:
    return pin.Quaternion(R).coeffs().tolist()  # (x, y, z, w), three.js order too


def _add_track(tracks: dict, path: str, positions: np.ndarray, rotations: np.ndarray, scales: np.ndarray) -> None:
    """Record one node's clip: positions (F, 3), rotations (F, 3, 3), scales (F, 3)."""
    quats = np.array([_quaternion_xyzw(R) for R in rotations])
    # Keep quaternions on one hemisphere so the interpolation between keys takes the short way.
    for i in range(1, len(quats)):
        if np.dot(quats[i], quats[i - 1]) < 0:
            quats[i] = -quats[i]
    tracks[path] = (np.asarray(positions, float), quats, np.asarray(scales, float))


@dataclass
class _Drawing:
    """Meshcat paths of the animated nodes and their tracks, filled by :func:`_draw_scene`."""

    tracks: dict = field(default_factory=dict)  # path -> (positions, quaternions, scales)
    visible: dict = field(default_factory=dict)  # path -> (F,) bool
    body_nodes: dict = field(default_factory=dict)  # body name -> list of meshcat paths


def _mesh_color(index: int) -> int:
    return _HAND_COLORS[index % len(_HAND_COLORS)]


def _indexed_mesh(geometry_object: pin.GeometryObject):
    """A mesh geometry as an indexed triangle mesh (float32 vertices, uint32 faces) in the mesh file's
    own coordinates: Pinocchio's BVH has ``meshScale`` applied, undone here since the scale track
    applies it (a mirrored mesh stays a mirror, with its faces the right way out)."""
    import coal
    import meshcat.geometry as mg

    bvh = geometry_object.geometry
    if not isinstance(bvh, coal.BVHModelBase) or bvh.num_tris == 0:
        return None
    faces = np.array([[tri[0], tri[1], tri[2]] for tri in (bvh.tri_indices(k) for k in range(bvh.num_tris))], dtype=np.uint32)
    scale = np.asarray(geometry_object.meshScale, float)
    if np.any(scale == 0):
        return None
    vertices = np.asarray(bvh.vertices(), float) / scale
    return mg.TriangularMeshGeometry(vertices, faces)


def _material(geometry_object: pin.GeometryObject):
    import meshcat.geometry as mg

    r, g, b, a = (float(c) for c in geometry_object.meshColor)
    material = mg.MeshPhongMaterial(color=int(r * 255) * 65536 + int(g * 255) * 256 + int(b * 255))
    if a < 1.0:
        material.transparent, material.opacity = True, a
    return material


def _load_body(vis: Any, body: Body, meshes: str = "indexed") -> list[str]:
    """Load a body's visual geometry under ``/<body.name>`` with Pinocchio's meshcat loader.

    ``meshes="file"`` embeds the mesh files as they are (binary STL: 50 bytes a triangle);
    ``"indexed"`` sends the meshes as indexed triangles (about 3x smaller, smooth-shaded).
    """
    from pinocchio.visualize import MeshcatVisualizer

    if meshes not in ("file", "indexed"):
        raise InputError(f"replay: meshes must be 'file' or 'indexed', got {meshes!r}")
    geometry_model = body.geometry_model
    indexed = {}
    if meshes == "indexed":
        geometry_model = pin.GeometryModel()
        for g in body.geometry_model.geometryObjects:
            mesh = _indexed_mesh(g) if g.meshPath and os.path.isfile(g.meshPath) else None
            if mesh is not None:
                indexed[g.name] = (mesh, _material(g))
            else:
                geometry_model.addGeometryObject(g)
    viz = MeshcatVisualizer(body.model, None, geometry_model)
    viz.initViewer(viewer=vis)
    viz.loadViewerModel(rootNodeName=body.name)
    paths = []
    for g in body.geometry_model.geometryObjects:
        path = f"{body.name}/visuals/{g.name}"
        if g.name in indexed:
            vis[path].set_object(*indexed[g.name])
        paths.append(path)
    return paths


def _thin(points: np.ndarray, max_points: int = 2000) -> np.ndarray:
    """At most ``max_points`` evenly spaced rows of a path (a 1 kHz log has far more than a line needs)."""
    if len(points) <= max_points:
        return points
    return points[np.unique(np.linspace(0, len(points) - 1, max_points).round().astype(int))]


def _has_stiffness(scene: ReplayScene, h: int) -> bool:
    """Whether hand ``h`` gets an ellipsoid: its stiffness is logged (finite) at some time."""
    if scene.stiffness is None or scene.hand_pos is None:
        return False
    return bool(np.isfinite(scene.stiffness[:, h]).all(axis=(1, 2)).any())


def _fill_gaps(values: np.ndarray) -> np.ndarray:
    """Rows with NaN take the previous finite row (the first finite one before any)."""
    values = np.array(values, float)
    ok = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    index = np.where(ok, np.arange(len(values)), -1)
    index = np.maximum.accumulate(index)
    index[index < 0] = int(np.argmax(ok))
    return values[index]


def _draw_scene(vis: Any, scene: ReplayScene, meshes: str = "indexed") -> dict[str, list[str]]:
    """Set every object of the scene once (meshes, lines, ellipsoids). Returns body -> node paths."""
    import meshcat.geometry as mg

    nodes = {body.name: _load_body(vis, body, meshes) for body in scene.bodies}
    for name, pose in scene.frames.items():
        vis[f"frames/{name}"].set_object(mg.triad(0.25 if name == "world" else 0.15))
    for h, hand in enumerate(scene.hand_names):
        color = _mesh_color(h)
        planned = None if scene.planned_path is None else scene.planned_path[:, h, :]
        if planned is not None and np.isfinite(planned).all(axis=1).sum() >= 2:
            points = _thin(planned[np.isfinite(planned).all(axis=1)]).T.astype(np.float32)
            vis[f"paths/planned/{hand}"].set_object(
                mg.Line(mg.PointsGeometry(points), mg.LineBasicMaterial(color=color, linewidth=3, transparent=True, depthTest=False))
            )
        if scene.hand_pos is not None:
            points = _thin(scene.hand_pos[:, h, :]).T.astype(np.float32)
            vis[f"paths/executed/{hand}"].set_object(
                mg.Line(mg.PointsGeometry(points), mg.LineBasicMaterial(color=_EXECUTED_COLOR))
            )
        if _has_stiffness(scene, h):
            vis[f"stiffness/{hand}"].set_object(
                mg.Sphere(1.0), mg.MeshLambertMaterial(color=color, transparent=True, opacity=0.45, depthTest=False, depthWrite=False)
            )
        if scene.command_pos is not None:
            vis[f"command/{hand}"].set_object(
                mg.Sphere(0.025), mg.MeshLambertMaterial(color=_COMMAND_COLOR, transparent=True, opacity=0.9, depthTest=False, depthWrite=False)
            )
    return nodes


def _scene_tracks(scene: ReplayScene, nodes: dict[str, list[str]], rows: np.ndarray) -> _Drawing:
    """Poses of every drawn node at the log rows ``rows`` (one per animation frame)."""
    drawing = _Drawing(body_nodes=nodes)
    n_frames = rows.size
    for body in scene.bodies:
        data = body.model.createData()
        geometry_data = pin.GeometryData(body.geometry_model)
        n_geoms = len(body.geometry_model.geometryObjects)
        positions = np.empty((n_geoms, n_frames, 3))
        rotations = np.empty((n_geoms, n_frames, 3, 3))
        for f, row in enumerate(rows):
            pin.updateGeometryPlacements(body.model, data, body.geometry_model, geometry_data, body.q[row])
            for g in range(n_geoms):
                positions[g, f] = geometry_data.oMg[g].translation
                rotations[g, f] = geometry_data.oMg[g].rotation
        for g, geometry in enumerate(body.geometry_model.geometryObjects):
            scales = np.broadcast_to(np.asarray(geometry.meshScale, float), (n_frames, 3))
            _add_track(drawing.tracks, nodes[body.name][g], positions[g], rotations[g], scales)
    for name, pose in scene.frames.items():
        pose = np.asarray(pose, float)
        poses = pose[rows] if pose.ndim == 3 else np.broadcast_to(pose, (n_frames, 4, 4))
        _add_track(drawing.tracks, f"frames/{name}", poses[:, :3, 3], poses[:, :3, :3], np.ones((n_frames, 3)))
    for h, hand in enumerate(scene.hand_names):
        if _has_stiffness(scene, h):
            K = _fill_gaps(scene.stiffness[:, h])
            rotations, axes = zip(*(stiffness_ellipsoid(K[row]) for row in rows))
            _add_track(
                drawing.tracks, f"stiffness/{hand}", scene.hand_pos[rows, h], np.array(rotations), np.array(axes)
            )
        if scene.command_pos is not None:
            command = scene.command_pos[rows, h]
            shown = np.all(np.isfinite(command), axis=1)
            if scene.link_up is not None:
                shown &= scene.link_up[rows]
            # Where nothing is shown keep the last shown position, so the sphere does not fly around.
            filled = np.zeros_like(command)
            last = scene.hand_pos[rows[0], h] if scene.hand_pos is not None else np.zeros(3)
            for f in range(n_frames):
                if np.all(np.isfinite(command[f])):
                    last = command[f]
                filled[f] = last
            _add_track(
                drawing.tracks,
                f"command/{hand}",
                filled,
                np.broadcast_to(np.eye(3), (n_frames, 3, 3)),
                np.ones((n_frames, 3)),
            )
            drawing.visible[f"command/{hand}"] = shown
    return drawing


def _compress(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Key frames of one track: all frames, or first and last when the value never changes."""
    frames = np.arange(len(values))
    if len(values) > 2 and np.allclose(values, values[0], atol=1e-7, rtol=0.0):
        return frames[[0, -1]], values[[0, -1]]
    return frames, values


def build_animation(drawing: _Drawing, fps: float):
    """A ``meshcat.animation.Animation`` with one clip per node: position, quaternion, scale tracks.

    Constant tracks keep only their first and last keys (the file stays small; three.js holds them).
    Boolean ``visible`` tracks are added for nodes that appear and disappear (the command target).
    """
    from meshcat.animation import Animation, AnimationClip, AnimationTrack
    from meshcat.path import Path as MeshcatPath

    animation = Animation(default_framerate=fps)
    for path, (positions, quats, scales) in drawing.tracks.items():
        tracks = {}
        for prop, jstype, values in (
            ("position", "vector3", positions),
            ("quaternion", "quaternion", quats),
            ("scale", "vector3", scales),
        ):
            keys, kept = _compress(np.round(np.asarray(values, float), 6))
            tracks[prop] = AnimationTrack(prop, jstype, keys.tolist(), kept.tolist())
        if path in drawing.visible:
            shown = np.asarray(drawing.visible[path], bool)
            # A discrete track: a key wherever the visibility changes, plus both ends.
            change = np.flatnonzero(np.diff(shown.astype(int))) + 1
            keys = np.unique(np.concatenate(([0], change, [len(shown) - 1])))
            tracks["visible"] = AnimationTrack("visible", "boolean", keys.tolist(), [bool(shown[k]) for k in keys])
        node = MeshcatPath(("meshcat",) + tuple(p for p in path.split("/") if p))
        animation.clips[node] = AnimationClip(tracks=tracks, fps=fps)
    return animation


# --------------------------------------------------------------------------------------------------
# The in-process window: meshcat's scene tree without its server.


class RecordingWindow:
    """A stand-in for meshcat's ``ViewerWindow`` that records commands instead of sending them.

    It keeps the commands in meshcat's own scene tree (``meshcat.servers.tree``) with the same rules
    as meshcat's server (a ``set_object`` clears the node's properties; ``delete`` drops a subtree),
    and writes them into a single HTML page. No process, no socket.
    """

    server_proc = None
    web_url = None

    def __init__(self) -> None:
        from meshcat.servers.tree import SceneTree

        self.tree = SceneTree()
        self.n_commands = 0

    def send(self, command: Any) -> None:
        import umsgpack
        from meshcat.servers.tree import SceneTree, find_node

        data = command.lower()
        # Single precision is what three.js stores anyway; it halves the size of the animation.
        packed = umsgpack.packb(data, force_float_precision="single")
        path = [p for p in data.get("path", "").split("/") if p]
        kind = data["type"]
        self.n_commands += 1
        if kind == "delete":
            if path:
                parent = find_node(self.tree, path[:-1])
                parent.pop(path[-1], None)
            else:
                self.tree = SceneTree()
            return
        node = find_node(self.tree, path)
        if kind == "set_object":
            node.object = packed
            node.properties = []
        elif kind == "set_transform":
            node.transform = packed
        elif kind == "set_property":
            node.properties.append(packed)
        elif kind == "set_animation":
            node.animation = packed
        else:
            raise InputError(f"replay: meshcat command '{kind}' cannot be recorded")

    def get_scene_commands(self) -> str:
        """The recorded scene as JavaScript statements, in meshcat's tree order (as its server
        replays a scene): ``replayCommand("<base64 msgpack>");`` each. Meshcat's own static page
        wraps each command in ``fetch("data:...")``; decoding in place instead keeps the page free
        of pending requests (headless chromium's virtual time now and then stalled on them) and
        has the whole scene loaded when the script ends."""
        import base64
        from meshcat.servers.tree import walk

        parts = []
        for node in walk(self.tree):
            blobs = ([node.object] if node.object is not None else []) + list(node.properties)
            blobs += [b for b in (node.transform, node.animation) if b is not None]
            parts.extend(f'replayCommand("{base64.b64encode(b).decode("ascii")}");\n' for b in blobs)
        return "".join(parts)

    def static_html(self, title: str = "MeshCat", legend: str = "", t0: float = 0.0, camera: str = "null") -> str:
        """One self-contained HTML page: three.js/meshcat inlined, the scene, a time-seek hook."""
        from meshcat.servers.zmqserver import VIEWER_ROOT  # meshcat's bundled viewer (dist)

        with open(os.path.join(VIEWER_ROOT, "main.min.js"), encoding="utf-8") as f:
            main_js = f.read()
        # An inline script must not contain "</script"; meshcat's bundle does not, check anyway.
        if "</script" in main_js.lower():
            raise InputError("replay: meshcat's main.min.js contains '</script' and cannot be inlined")
        return _HTML_TEMPLATE.format(
            title=_html.escape(title),
            main_js=main_js,
            commands=self.get_scene_commands(),
            legend=legend,
            t0=f"{float(t0):.6f}",
            camera=camera,
            seek_js=_SEEK_JS,
        )


# Reads "#t=<seconds>" or "?t=<seconds>": pauses the animation there once meshcat has loaded it.
# Also places the camera (replayCamera) and shows the replay time in the legend.
_SEEK_JS = """
(function () {
  var t0 = parseFloat(document.body.dataset.t0 || "0");
  var label = document.getElementById("replay-time");
  var optionLabel = document.getElementById("replay-option");
  var options = optionLabel ? JSON.parse(optionLabel.dataset.options) : null;
  function show() {
    var now = t0 + viewer.animator.time;
    if (label) { label.textContent = "t = " + now.toFixed(2) + " s"; }
    if (options) {
      var i = 0;
      while (i + 1 < options.t.length && options.t[i + 1] <= now) { i++; }
      optionLabel.textContent = options.text[i];
    }
  }
  setInterval(show, 100);
  if (replayCamera) {
    // meshcat's orbit controls look at the three.js origin; three.js is y-up: (x, y, z) -> (x, z, -y).
    var p = replayCamera.position, g = replayCamera.target;
    viewer.camera.position.set(p[0], p[2], -p[1]);
    viewer.controls.target.set(g[0], g[2], -g[1]);
    viewer.controls.update();
    viewer.set_dirty();
  }
  function requested() {
    var params = new URLSearchParams(location.hash.slice(1) || location.search.slice(1));
    var t = parseFloat(params.get("t"));
    return isFinite(t) ? t - t0 : null;
  }
  function seek(target, tries) {
    var a = viewer.animator;
    // The drawing commands run asynchronously: wait (up to 10 s) for the animation to be loaded.
    if (a.actions.length === 0) {
      if (tries < 400) { setTimeout(function () { seek(target, tries + 1); }, 25); }
      return;
    }
    a.pause();
    a.seek(target);
    a.display_progress(target);
    show();
    document.body.dataset.seeked = "1";
  }
  var target = requested();
  if (target !== null) { seek(target, 0); }
  window.addEventListener("hashchange", function () {
    var t = requested();
    if (t !== null) { seek(t, 0); }
  });
})();
"""

_HTML_TEMPLATE = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#replay-info {{ position: absolute; left: 8px; bottom: 8px; font: 13px sans-serif; color: #fff;
  background: rgba(0, 0, 0, 0.45); padding: 6px 8px; border-radius: 4px; pointer-events: none; }}
#replay-info .sw {{ display: inline-block; width: 10px; height: 10px; margin-right: 4px; }}
</style>
</head>
<body data-t0="{t0}">
<div id="meshcat-pane"></div>
{legend}
<script>
{main_js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
function replayCommand(b64) {{
  var text = atob(b64), bytes = new Uint8Array(text.length);
  for (var i = 0; i < text.length; i++) {{ bytes[i] = text.charCodeAt(i); }}
  viewer.handle_command_bytearray(bytes);
}}
{commands}
</script>
<script>
var replayCamera = {camera};
{seek_js}
</script>
</body>
</html>
"""


def _legend_html(scene: ReplayScene) -> str:
    """The legend box of the page (plain HTML, no script)."""
    items = []
    for h, hand in enumerate(scene.hand_names):
        items.append(f'<span class="sw" style="background:#{_mesh_color(h):06x}"></span>{_html.escape(hand)} hand')
    parts = [
        f"<b>{_html.escape(scene.title)}</b> &nbsp; <span id=\"replay-time\">t = 0.00 s</span><br>",
        " &nbsp; ".join(items),
    ]
    if scene.stiffness is not None:
        parts.append(
            "<br>ellipsoids: stiffness, semi-axes "
            f"{R_REF * 100:.0f} cm &middot; sqrt({K_REF:.0f} N/m / k) (bigger = more compliant)"
        )
    if scene.planned_path is not None:
        parts.append("<br>coloured line: planned hand path; grey: executed")
    elif scene.hand_pos is not None:
        parts.append("<br>grey line: executed hand path")
    if scene.command_pos is not None:
        parts.append(
            f'<br><span class="sw" style="background:#{_COMMAND_COLOR:06x}"></span>'
            "operator command (hidden while the link is down)"
        )
    if scene.option is not None and scene.option_p is not None:
        # the option planned with and its probability, 10 times a second (read by _SEEK_JS)
        import json

        rows = _sample_indices(scene.t, 10.0)
        texts = []
        for r in rows:
            i = int(scene.option[r]) if np.isfinite(scene.option[r]) else 0
            ps = ", ".join(f"{n} {scene.option_p[r, j]:.2f}" for j, n in enumerate(scene.option_names))
            texts.append(f"option: {scene.option_names[i]} (p: {ps})")
        data = _html.escape(json.dumps({"t": [round(float(scene.t[r]), 3) for r in rows], "text": texts}), quote=True)
        parts.append(f'<br><span id="replay-option" data-options="{data}">{_html.escape(texts[0])}</span>')
    parts.append("<br>open at a time: add #t=SECONDS to the address")
    return '<div id="replay-info">' + "".join(parts) + "</div>"


def _floor_height(scene: ReplayScene) -> float:
    """Height [m] of the robot's soles (frames named ``*sole*``) at the first frame, else of its lowest
    visual geometry placement: the grid is drawn there so a fixed-base robot stands on it."""
    body = scene.bodies[0]
    data = body.model.createData()
    pin.framesForwardKinematics(body.model, data, body.q[0])
    soles = [data.oMf[i].translation[2] for i, f in enumerate(body.model.frames) if "sole" in f.name]
    if soles:
        return float(min(soles))
    geometry_data = pin.GeometryData(body.geometry_model)
    pin.updateGeometryPlacements(body.model, data, body.geometry_model, geometry_data)
    heights = [placement.translation[2] for placement in geometry_data.oMg]
    return float(min(heights)) if heights else 0.0


def _camera_target(scene: ReplayScene) -> np.ndarray:
    """Where the camera looks [m] (world): the mean position of the hands the controller drives (all
    hands when it drives none), pulled towards the objects the task is about."""
    if scene.hand_pos is None:
        return np.array([0.0, 0.0, 0.8])
    driven = [h for h in range(len(scene.hand_names)) if _has_stiffness(scene, h)] or list(range(len(scene.hand_names)))
    target = scene.hand_pos[:, driven].reshape(-1, 3).mean(axis=0)
    objects = [pose[:3, 3] for name, pose in scene.frames.items() if name != "world" and np.ndim(pose) == 2]
    if objects:
        target = 0.5 * target + 0.5 * np.mean(objects, axis=0)
    return target


def _camera_offset(scene: ReplayScene, target: np.ndarray) -> np.ndarray:
    """Camera position relative to the target [m]: in front of the robot (+x), above, on the side of
    the action (a target right of the torso is seen from the right)."""
    side = -1.0 if target[1] < -0.05 else 1.0
    return np.array([0.9, 0.55 * side, 0.35])


def _camera_json(target: np.ndarray, offset: Sequence[float]) -> str:
    """Camera for the page: orbit target and position [m] (world, z up) as a JS object literal."""
    import json

    position = np.asarray(target, float) + np.asarray(offset, float)
    return json.dumps({"target": [round(float(v), 4) for v in target], "position": [round(float(v), 4) for v in position]})


def render_html(
    scene: ReplayScene, fps: float = 30.0, camera_offset: Sequence[float] | None = None, meshes: str = "indexed"
) -> str:
    """The static replay of ``scene`` as one HTML string (no server, no network); ``meshes`` as in
    :func:`static_html`, ``camera_offset`` [m] the camera's position from the point it looks at."""
    import meshcat

    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= 240):
        raise InputError(f"replay: fps must be a number in (0, 240], got {fps!r}")
    window = RecordingWindow()
    vis = meshcat.Visualizer(window=window)
    nodes = _draw_scene(vis, scene, meshes)
    floor = np.eye(4)
    floor[2, 3] = _floor_height(scene)
    vis["/Grid"].set_transform(floor)
    rows = _sample_indices(scene.t, fps)
    drawing = _scene_tracks(scene, nodes, rows)
    vis.set_animation(build_animation(drawing, fps), play=True, repetitions=1)
    target = _camera_target(scene)
    camera = _camera_json(target, _camera_offset(scene, target) if camera_offset is None else camera_offset)
    return window.static_html(title=scene.title, legend=_legend_html(scene), t0=scene.t[0], camera=camera)


def static_html(
    log: Any,
    path: str | os.PathLike,
    fps: float = 30.0,
    robot: Any = None,
    objects: Sequence[Any] | None = None,
    meshes: str = "indexed",
) -> Path:
    """Write the self-contained HTML replay of a run's ``log`` to ``path``; returns the path.

    ``fps`` [frames/s] sets how many poses per second are stored (file size grows linearly with
    it). ``robot`` and ``objects`` as in :func:`scene_from_log` (by default taken from the header).
    ``meshes``: ``"indexed"`` (default) sends the robot's meshes as indexed triangles, ``"file"``
    embeds the mesh files as they are (about 3x larger; flat-shaded STL facets).
    """
    scene = log if isinstance(log, ReplayScene) else scene_from_log(log, robot=robot, objects=objects)
    out = Path(path)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render_html(scene, fps=fps, meshes=meshes), encoding="utf-8")
    return out


# --------------------------------------------------------------------------------------------------
# Live view: a real meshcat server, always stopped.


def _objects_q(observation: Any, objects: Sequence[Any]) -> list[np.ndarray] | None:
    """Object configurations from a ``teleassist.sim`` observation's ``objects`` states, in order."""
    states = getattr(observation, "objects", None)
    if not isinstance(states, Mapping):
        return None
    out = []
    for obj in objects:
        state = states.get(getattr(obj, "name", None))
        if state is None:
            return None
        if getattr(state, "angle", None) is not None:
            out.append(np.array([state.angle], float))
        elif getattr(state, "position", None) is not None and getattr(state, "quaternion", None) is not None:
            out.append(np.concatenate([state.position, state.quaternion]).astype(float))
        else:
            return None
    return out


class LiveViewer:
    """A live meshcat view of a running simulation (opt-in).

    Use as a context manager; the meshcat server process started on entry is stopped on exit, also
    when the body raises or on Ctrl-C::

        with LiveViewer(robot, objects) as live:
            ...
            live.update(observation)   # at most ``rate`` [Hz] (wall clock); extra calls are dropped

    ``observation``: a ``teleassist.sim`` observation (``q``, ``objects`` states), or a mapping with
    ``q`` (robot configuration) and, optionally, ``objects_q`` (one configuration per object, in the
    order given).
    """

    def __init__(self, robot: Any, objects: Sequence[Any] = (), rate: float = 20.0, open_browser: bool = False):
        if not rate > 0:
            raise InputError(f"LiveViewer: rate must be > 0 Hz, got {rate!r}")
        self._robot = robot
        self._objects = list(objects)
        self._min_interval = 1.0 / float(rate)
        self._open = open_browser
        self._last = -math.inf
        self.vis = None
        self.url: str | None = None
        self._visualizers: list = []
        self.n_updates = 0

    @property
    def server_process(self):
        return None if self.vis is None else getattr(self.vis.window, "server_proc", None)

    def __enter__(self) -> LiveViewer:
        import meshcat
        from pinocchio.visualize import MeshcatVisualizer

        self.vis = meshcat.Visualizer()
        try:
            import zmq

            # A dead server must not hang the simulation: give up on a reply after 10 s.
            self.vis.window.zmq_socket.setsockopt(zmq.RCVTIMEO, 10000)
            self.vis.window.zmq_socket.setsockopt(zmq.LINGER, 0)
            self.url = self.vis.url()
            q0 = getattr(self._robot, "q_default", None)
            body = _robot_body(self._robot, np.atleast_2d(q0) if q0 is not None else np.zeros((1, self._robot_model().nq)))
            bodies = [body] + _object_bodies(self._objects, None, 1) if self._objects else [body]
            for b in bodies:
                viz = MeshcatVisualizer(b.model, None, b.geometry_model)
                viz.initViewer(viewer=self.vis)
                viz.loadViewerModel(rootNodeName=b.name)
                viz.display(b.q[0])
                self._visualizers.append(viz)
            if self._open:
                self.vis.open()
        except BaseException:
            self.close()
            raise
        return self

    def _robot_model(self) -> pin.Model:
        return self._robot[0] if isinstance(self._robot, tuple) else self._robot.model

    def update(self, observation: Any, force: bool = False) -> bool:
        """Show ``observation`` if at least ``1/rate`` s passed since the last shown one. Returns shown."""
        if self.vis is None:
            raise InputError("LiveViewer.update: use the viewer inside a 'with' block")
        now = time.monotonic()
        if not force and now - self._last < self._min_interval:
            return False
        self._last = now
        q = logdata.get(observation, "q")
        if q is None:
            raise InputError("LiveViewer.update: observation has no 'q'")
        self._visualizers[0].display(np.asarray(q, float))
        objects_q = logdata.get(observation, "objects_q")
        if objects_q is None:
            objects_q = _objects_q(observation, self._objects)
        if objects_q is not None:
            for viz, qo in zip(self._visualizers[1:], objects_q):
                viz.display(np.asarray(qo, float))
        self.n_updates += 1
        return True

    def close(self) -> None:
        """Stop the meshcat server process (idempotent)."""
        proc = self.server_process
        if self.vis is not None:
            self.vis.window.zmq_socket.close(linger=0)
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except Exception:
                proc.kill()
                proc.wait()
        self.vis = None
        self._visualizers = []

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

