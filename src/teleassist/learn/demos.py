"""Demonstrations: time stamps, states ``zeta = [x; xd]`` and the frames they were observed in.

A :class:`Demonstration` holds one recorded movement: time stamps ``t`` (T,) [s], world states
``states`` (T, d) laid out as :class:`~teleassist.frames.StateLayout` says (positions [m], velocities
[m/s]), and P frames (static, or time-varying over the same T steps). ``frame_states(j)`` is the movement
seen from frame j, ``X^(j)_t = A_j^-1 (zeta_t - b_j)``: the data TP-GMM learns from.

Loaders: :func:`load_pbdlib` reads pbdlib's demonstration files by content (the ``.mat`` layouts of
pbdlib-matlab's ``demos/data`` -- ``DataWithDeriv01``-like ``[x]`` with frames over ``[x; dx]``,
``Data01``-like ``[t; x]`` with frames over ``x``, ``Data02``-like ``[t; x]`` with frames over ``[t; x]``
-- and the ``.npz`` layout with ``x_n``, ``dx_n``, ``A_n``, ``b_n`` per demo); :func:`load_task_params`
reads new frame sets (``taskParams``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..frames import Frame, StateLayout, check_frames
from ..gauss import check_finite

__all__ = [
    "Demonstration",
    "align",
    "derivatives",
    "load_pbdlib",
    "load_task_params",
]

#: Step [s] used for pbdlib files that carry no time stamps (pbdlib's demos use dt = 0.01 s).
PBDLIB_DT = 0.01


def derivatives(t: np.ndarray, x: np.ndarray, method: str = "forward") -> np.ndarray:
    """Velocities of positions ``x`` (T, n) sampled at times ``t`` (T,).

    ``method="forward"``: ``xd_t = (x_{t+1} - x_t) / (t_{t+1} - t_t)`` and the last velocity 0 (pbdlib's
    convention in ``DataWithDeriv01``); ``"central"``: second-order differences (``numpy.gradient``).
    """
    t = check_finite(t, "t").reshape(-1)
    x = check_finite(x, "x")
    if x.ndim != 2 or x.shape[0] != t.size:
        raise InputError(f"x: expected shape ({t.size}, n) to match t, got {x.shape}")
    if t.size < 2:
        raise InputError("t: a demonstration needs at least 2 samples to differentiate")
    if method == "forward":
        xd = np.zeros_like(x)
        xd[:-1] = np.diff(x, axis=0) / np.diff(t)[:, None]
        return xd
    if method == "central":
        return np.gradient(x, t, axis=0)
    raise InputError(f"method: expected 'forward' or 'central', got {method!r}")


def _default_layout(d: int) -> StateLayout:
    """``[x; xd]`` for an even state size, ``[t; x; xd]`` (time first, as pbdlib) for an odd one."""
    if d % 2:
        if d < 3:
            raise InputError(f"states: state size {d} is too small for [t; x; xd]; give the StateLayout explicitly")
        return StateLayout(1, (d - 1) // 2, 2, time=True)
    return StateLayout(1, d // 2, 2)


class Demonstration:
    """One demonstration: ``t`` (T,) [s], ``states`` (T, d), ``frames`` (P frames on the state).

    Parameters
    ----------
    t : strictly increasing time stamps [s].
    states : world states, rows ``zeta_t`` laid out by ``layout`` (default: one hand, ``[x; xd]``, or
        ``[t; x; xd]`` for an odd state size; with time in the state its column must equal ``t``).
    frames : P :class:`Frame` objects acting on the state; a time-varying frame must have T steps.
    layout : the :class:`StateLayout`; its size must equal d.
    name : used in error messages.
    """

    def __init__(
        self,
        t: np.ndarray,
        states: np.ndarray,
        frames: Sequence[Frame],
        layout: StateLayout | None = None,
        name: str = "demo",
    ) -> None:
        self.name = str(name)
        t = check_finite(t, f"{self.name}: t").reshape(-1).copy()
        states = check_finite(states, f"{self.name}: states").copy()
        if states.ndim != 2 or states.shape[0] != t.size:
            raise InputError(f"{self.name}: states: expected shape ({t.size}, d) to match t, got {states.shape}")
        if t.size < 2:
            raise InputError(f"{self.name}: t: needs at least 2 samples, got {t.size}")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise InputError(f"{self.name}: t: time stamps must increase strictly (t[{k}] = {t[k]}, t[{k + 1}] = {t[k + 1]})")
        self.layout = _default_layout(states.shape[1]) if layout is None else layout
        if self.layout.size != states.shape[1]:
            raise InputError(f"{self.name}: states: layout {self.layout} has size {self.layout.size}, states have {states.shape[1]}")
        if self.layout.time and not np.allclose(states[:, 0], t, rtol=1e-9, atol=1e-9):
            raise InputError(f"{self.name}: states: the time column (state 0) differs from t")
        self.t = t
        self.states = states
        self.frames = check_frames(frames, states.shape[1], t.size, name=f"{self.name}: frames")
        for arr in (self.t, self.states):
            arr.flags.writeable = False

    @classmethod
    def from_positions(
        cls,
        t: np.ndarray,
        x: np.ndarray,
        frames: Sequence[Frame],
        layout: StateLayout | None = None,
        method: str = "forward",
        name: str = "demo",
        xd: np.ndarray | None = None,
    ) -> Demonstration:
        """A demonstration ``[x; xd]`` (or ``[t; x; xd]`` for a layout with time) from positions ``x``
        (T, H*D); velocities ``xd`` as given, else by :func:`derivatives`.

        Frames may act on the full state or on the positions only (size H*D); the latter are lifted
        with :meth:`StateLayout.lift_position_map`.
        """
        x = check_finite(x, f"{name}: x")
        if x.ndim != 2:
            raise InputError(f"{name}: x: expected shape (T, n), got {x.shape}")
        layout = StateLayout(1, x.shape[1], 2) if layout is None else layout
        if layout.order != 2 or layout.n_pos != x.shape[1]:
            raise InputError(f"{name}: x: layout {layout} expects {layout.n_pos} positions and order 2, got {x.shape[1]}")
        xd = derivatives(t, x, method) if xd is None else check_finite(xd, f"{name}: xd")
        if xd.shape != x.shape:
            raise InputError(f"{name}: xd: expected shape {x.shape} to match x, got {xd.shape}")
        lifted = []
        for j, f in enumerate([frames] if isinstance(frames, Frame) else frames):
            if isinstance(f, Frame) and f.dim == layout.n_pos:
                A, b = layout.lift_position_map(f.A, f.b)
                f = Frame(A, b, name=f.name)
            lifted.append(f)
        cols = [np.asarray(t, float).reshape(-1, 1)] if layout.time else []
        return cls(t, np.hstack(cols + [x, xd]), lifted, layout=layout, name=name)

    # -- properties ---------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return self.t.size

    @property
    def dim(self) -> int:
        return self.states.shape[1]

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def dt(self) -> float:
        """Median time step [s]."""
        return float(np.median(np.diff(self.t)))

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, self.layout.position_index()]

    @property
    def velocities(self) -> np.ndarray:
        return self.states[:, self.layout.velocity_index()]

    @property
    def phase(self) -> np.ndarray:
        """Normalized time in [0, 1] (0 at the first sample, 1 at the last)."""
        return (self.t - self.t[0]) / (self.t[-1] - self.t[0])

    def __repr__(self) -> str:
        return f"Demonstration({self.name!r}, T={self.n_steps}, d={self.dim}, P={self.n_frames})"

    # -- views and transforms -----------------------------------------------------------------------
    def frame_states(self, j: int) -> np.ndarray:
        """The states seen from frame j: ``X_t = A_j^-1 (zeta_t - b_j)``, shape (T, d)."""
        if not -self.n_frames <= j < self.n_frames:
            raise InputError(f"j: frame index out of range 0..{self.n_frames - 1}, got {j}")
        return self.frames[j].points_from_world(self.states)

    def resample(self, n_steps: int) -> Demonstration:
        """The same movement linearly interpolated at ``n_steps`` equally spaced times over ``[t_0, t_end]``.

        Time-varying frames are interpolated entry-wise (fine for slowly varying frames)."""
        n = int(n_steps)
        if n < 2:
            raise InputError(f"n_steps: expected at least 2, got {n_steps}")
        t_new = np.linspace(self.t[0], self.t[-1], n)
        states = np.stack([np.interp(t_new, self.t, self.states[:, i]) for i in range(self.dim)], axis=1)
        idx = np.interp(t_new, self.t, np.arange(self.n_steps))
        frames = [f.resample(idx) for f in self.frames]
        return Demonstration(t_new, states, frames, layout=self.layout, name=self.name)

    def with_frames(self, frames: Sequence[Frame]) -> Demonstration:
        """A copy with other frames (e.g. a subset, or re-estimated poses)."""
        return Demonstration(self.t, self.states, frames, layout=self.layout, name=self.name)


def align(demos: Sequence[Demonstration], n_steps: int | None = None) -> list[Demonstration]:
    """Resample every demonstration to ``n_steps`` samples (default: the longest one's), over its own
    duration: a linear time alignment, phase ``t / t_end`` matched across demonstrations."""
    demos = list(demos)
    if not demos:
        raise InputError("demos: empty list")
    n = max(d.n_steps for d in demos) if n_steps is None else int(n_steps)
    return [d.resample(n) for d in demos]


# ---------------------------------------------------------------------------------------------------
# pbdlib files
# ---------------------------------------------------------------------------------------------------


def _is_time_row_frame(A: np.ndarray, b: np.ndarray) -> bool:
    return bool(
        A.shape[0] >= 2
        and np.isclose(A[0, 0], 1.0)
        and np.allclose(A[0, 1:], 0.0)
        and np.allclose(A[1:, 0], 0.0)
        and np.isclose(b[0], 0.0)
    )


def _frame_from_file(A: np.ndarray, b: np.ndarray, D: int, where: str) -> Frame:
    """A frame on ``[x; dx]`` (size 2D) from a pbdlib (A, b) over [x; dx], x or [t; x]."""
    A = np.asarray(A, float)
    b = np.asarray(b, float).reshape(-1)
    layout = StateLayout(1, D, 2)
    if A.shape == (2 * D, 2 * D) and b.shape == (2 * D,):
        return Frame(A, b, name=where)
    if A.shape == (D + 1, D + 1) and b.shape == (D + 1,) and _is_time_row_frame(A, b):
        A, b = A[1:, 1:], b[1:]
    if A.shape == (D, D) and b.shape == (D,):
        A2, b2 = layout.lift_position_map(A, b)
        return Frame(A2, b2, name=where)
    raise InputError(f"{where}: A {A.shape}, b {b.shape} fit none of [x; dx] ({2 * D}), x ({D}) or [t; x] ({D + 1}) frames")


def _field(obj: object, name: str, where: str) -> object:
    if not hasattr(obj, name):
        raise InputError(f"{where}: missing field {name!r}")
    return getattr(obj, name)


def _with_time_row(f: Frame) -> Frame:
    """A frame on ``[x; dx]`` extended to ``[t; x; dx]`` (time unchanged): ``blockdiag(1, A)``, ``[0; b]``."""
    d = f.dim
    A = np.zeros((d + 1, d + 1))
    A[0, 0] = 1.0
    A[1:, 1:] = f.A
    return Frame(A, np.concatenate([[0.0], f.b]), name=f.name)


def _quaternion_permutation(D: int, quaternions: Sequence[int], order: str, where: str) -> np.ndarray:
    """Permutation of the D position coordinates putting each quaternion in Pinocchio's (x, y, z, w) order."""
    if order not in ("wxyz", "xyzw"):
        raise InputError(f"quaternion_order: expected 'wxyz' (pbdlib-matlab) or 'xyzw' (Pinocchio), got {order!r}")
    perm = np.arange(D)
    used: set[int] = set()
    for i in quaternions:
        i = int(i)
        if i < 0 or i + 4 > D or used & set(range(i, i + 4)):
            raise InputError(f"{where}: quaternions: block {i}..{i + 3} does not fit {D} position coordinates or overlaps")
        used |= set(range(i, i + 4))
        if order == "wxyz":
            perm[i : i + 4] = [i + 1, i + 2, i + 3, i]
    return perm


def _load_mat_demos(path: Path, dt: float | None, method: str, time_in_state: bool | None = None,
                    quaternions: Sequence[int] = (), quaternion_order: str = "wxyz") -> list[Demonstration]:
    from scipy.io import loadmat

    try:
        m = loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as err:  # scipy raises several types for unreadable files
        raise InputError(f"{path}: not a readable .mat file ({err})") from err
    if "s" not in m:
        raise InputError(f"{path}: no demonstrations: expected a struct array 's' with fields Data0 and p")
    demos = []
    for n, s in enumerate(np.atleast_1d(m["s"])):
        where = f"{path.name}: s[{n}]"
        data0 = check_finite(np.atleast_2d(_field(s, "Data0", where)), f"{where}.Data0")
        ps = np.atleast_1d(_field(s, "p", where))
        As = [np.atleast_2d(np.asarray(_field(p, "A", f"{where}.p[{j}]"), float)) for j, p in enumerate(ps)]
        bs = [np.atleast_1d(np.asarray(_field(p, "b", f"{where}.p[{j}]"), float)) for j, p in enumerate(ps)]
        rows = data0.shape[0]
        n_a = As[0].shape[0]
        time_row = False
        full_time = False  # frames over [t; x; dx] (pbdlib's TP-HSMM layout: Data0 = [t; x], dData0 = dx)
        if n_a == 2 * rows - 1 and rows >= 2 and all(_is_time_row_frame(A, b) for A, b in zip(As, bs)):
            D, time_row, full_time = rows - 1, True, True
        elif n_a == 2 * rows:  # Data0 = x, frames over [x; dx]
            D = rows
        elif n_a == rows - 1:  # Data0 = [t; x], frames over x
            D, time_row = rows - 1, True
        elif n_a == rows and all(_is_time_row_frame(A, b) for A, b in zip(As, bs)):  # [t; x], frames over [t; x]
            D, time_row = rows - 1, True
        elif n_a == rows:  # Data0 = x, frames over x
            D = rows
        else:
            raise InputError(f"{where}: Data0 has {rows} rows but p[0].A is {As[0].shape}: unknown layout")
        keep_time = full_time if time_in_state is None else bool(time_in_state)
        if keep_time and not time_row:
            raise InputError(f"{where}: time_in_state: Data0 has no time row (layout x with frames over {n_a} rows)")
        if time_row:
            t = data0[0]
            x = data0[1:].T
        else:
            t = np.arange(data0.shape[1]) * (PBDLIB_DT if dt is None else float(dt))
            x = data0.T
        if time_row and dt is not None:
            t = np.arange(data0.shape[1]) * float(dt)
        xd = None
        if full_time:
            T = data0.shape[1]
            if hasattr(s, "dData0"):
                xd = check_finite(np.atleast_2d(s.dData0), f"{where}.dData0")
                if xd.shape != (D, T):
                    raise InputError(f"{where}.dData0: expected ({D}, {T}) (the derivatives of Data0's x), got {xd.shape}")
                xd = xd.T
            elif hasattr(s, "Data1"):
                d1 = check_finite(np.atleast_2d(s.Data1), f"{where}.Data1")
                if d1.shape != (2 * D + 1, T):
                    raise InputError(f"{where}.Data1: expected ({2 * D + 1}, {T}) ([t; x; dx]), got {d1.shape}")
                xd = d1[1 + D :].T
            frames = []
            for j, (A, b) in enumerate(zip(As, bs)):
                f = Frame(A, b, name=f"{where}.p[{j}]")
                frames.append(f if keep_time else Frame(A[1:, 1:], b[1:], name=f.name))
        else:
            frames = [_frame_from_file(A, b, D, f"{where}.p[{j}]") for j, (A, b) in enumerate(zip(As, bs))]
            if keep_time:
                frames = [_with_time_row(f) for f in frames]
        layout = StateLayout(1, D, 2, time=keep_time)
        if quaternions:
            perm_x = _quaternion_permutation(D, quaternions, quaternion_order, where)
            x = x[:, perm_x]
            xd = None if xd is None else xd[:, perm_x]
            o = layout.offset
            perm = np.concatenate([np.arange(o), o + perm_x, o + D + perm_x])
            frames = [Frame(f.A[np.ix_(perm, perm)], f.b[perm], name=f.name) for f in frames]
            for i in quaternions:
                norm = np.linalg.norm(x[:, int(i) : int(i) + 4], axis=1)
                if np.any(np.abs(norm - 1.0) > 1e-2):
                    k = int(np.argmax(np.abs(norm - 1.0)))
                    raise InputError(f"{where}: quaternion at rows {int(i)}..{int(i) + 3}: not unit (norm {norm[k]:.4g} at sample {k})")
                x[:, int(i) : int(i) + 4] /= norm[:, None]
        demos.append(Demonstration.from_positions(t, x, frames, layout, method=method, name=where, xd=xd))
    return demos


def _load_npz_demos(path: Path, dt: float | None) -> list[Demonstration]:
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    ids = sorted(int(k[2:]) for k in data if k.startswith("x_") and k[2:].isdigit())
    if not ids:
        raise InputError(f"{path}: no demonstrations: expected arrays x_0, dx_0, A_0, b_0, ...")
    raw = []
    for n in ids:
        where = f"{path.name}: demo {n}"
        for key in ("x", "dx", "A", "b"):
            if f"{key}_{n}" not in data:
                raise InputError(f"{where}: missing array '{key}_{n}'")
        x = check_finite(data[f"x_{n}"], f"{where}: x_{n}")
        dx = check_finite(data[f"dx_{n}"], f"{where}: dx_{n}")
        A = check_finite(data[f"A_{n}"], f"{where}: A_{n}")
        b = check_finite(data[f"b_{n}"], f"{where}: b_{n}")
        T, D = x.shape
        if dx.shape != (T, D) or A.ndim != 4 or A.shape[0] != T or A.shape[2:] != (D, D) or b.shape != (T, A.shape[1], D):
            raise InputError(
                f"{where}: expected x (T, D), dx (T, D), A (T, P, D, D), b (T, P, D); got "
                f"{x.shape}, {dx.shape}, {A.shape}, {b.shape}"
            )
        raw.append((where, x, dx, A, b))
    if dt is None:
        # No time stamps in this layout: the step that best explains the positions' increments by the
        # recorded velocities, in least squares over all demos (x_{t+1} - x_t ~ dt * dx_t).
        num = sum(float(np.sum(np.diff(x, axis=0) * dx[:-1])) for _, x, dx, _, _ in raw)
        den = sum(float(np.sum(dx[:-1] ** 2)) for _, x, dx, _, _ in raw)
        if den <= 0 or num <= 0:
            raise InputError(f"{path}: cannot infer the time step (velocities are zero); pass dt")
        dt = num / den
    demos = []
    for where, x, dx, A, b in raw:
        T, D = x.shape
        layout = StateLayout(1, D, 2)
        frames = []
        for j in range(A.shape[1]):
            A2, b2 = layout.lift_position_map(A[:, j], b[:, j])
            frames.append(Frame(A2, b2, name=f"{where}: frame {j}").static())
        demos.append(Demonstration(np.arange(T) * dt, np.hstack([x, dx]), frames, layout, name=where))
    return demos


def load_pbdlib(path: str | Path, dt: float | None = None, method: str = "forward", *,
                time_in_state: bool | None = None, quaternions: Sequence[int] = (),
                quaternion_order: str = "wxyz") -> list[Demonstration]:
    """Load pbdlib demonstrations (``.mat`` or ``.npz``) as :class:`Demonstration` objects ``[x; xd]``.

    The layout is found from the content:

    - ``.mat`` with a struct array ``s`` (fields ``Data0``, ``p[m].A``, ``p[m].b``): ``Data0`` is ``x``
      (frames over ``[x; dx]`` or over ``x``) or ``[t; x]`` (frames over ``x``, or over ``[t; x]`` with a
      unit time row, which is dropped). Velocities by :func:`derivatives` (``method``; pbdlib's is
      "forward"). Time from the file's time row, else ``dt`` (default 0.01 s, pbdlib's).
    - ``.mat`` where the frames act on ``[t; x; dx]`` (time as the first state variable, pbdlib's
      TP-HSMM layout): ``Data0 = [t; x]``, velocities from ``dData0`` (``dx``), else from ``Data1``
      (``[t; x; dx]``), else differentiated; ``p[m].A`` (1 + 2D)² with a unit time row. The demos then
      keep the time in the state (``StateLayout(time=True)``, so GMR can condition on it) unless
      ``time_in_state=False``; ``time_in_state=True`` keeps it for the ``[t; x]`` layouts too.
    - ``quaternions``: 0-based indices, within ``x``, where a unit quaternion starts (e.g. ``[3]`` for
      ``x = [p; q; ...]``); given in ``quaternion_order`` ("wxyz", pbdlib-matlab's ``qw qx qy qz``, or
      "xyzw"), they are returned in Pinocchio's (x, y, z, w) order -- states and frames permuted alike
      -- and renormalised (a norm off by more than 1 % is an error).
    - ``.npz`` with ``x_n`` (T, D), ``dx_n`` (T, D), ``A_n`` (T, P, D, D), ``b_n`` (T, P, D): states
      ``[x; dx]``, frame m mapping ``x = A x_m + b`` (a point seen from m is ``A^-1 (x - b)``); frames
      constant over time become static. There is no time in this layout: ``dt`` defaults to the step
      that best explains ``x`` by ``dx`` (least squares), so ``dx`` keeps its meaning.

    Raises :class:`InputError` naming the file and the field for anything else.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(128)
    if head.startswith(b"PK"):
        if quaternions or time_in_state:
            raise InputError(f"{path}: quaternions, time_in_state: the .npz layout has no time and no orientation")
        return _load_npz_demos(path, dt)
    if head.startswith(b"MATLAB") or path.suffix == ".mat":
        return _load_mat_demos(path, dt, method, time_in_state, quaternions, quaternion_order)
    raise InputError(f"{path}: neither a .mat nor a .npz file")


def load_task_params(path: str | Path, dim: int | None = None) -> list[list[Frame]]:
    """New frame sets from a pbdlib ``taskParams`` file: one list of P frames (on ``[x; dx]``) per situation.

    The file holds a struct array ``taskParams`` with fields ``p[m].A``, ``p[m].b`` over ``[t; x]``
    (unit time row), ``x`` or ``[x; dx]``. ``dim`` (D) is inferred from a time row when present, else
    ``A`` is taken to act on the positions (D = its size) unless ``dim`` says otherwise.
    """
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        m = loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as err:
        raise InputError(f"{path}: not a readable .mat file ({err})") from err
    key = "taskParams" if "taskParams" in m else ("s" if "s" in m else None)
    if key is None:
        raise InputError(f"{path}: expected a struct array 'taskParams' with field p")
    out = []
    for n, tp in enumerate(np.atleast_1d(m[key])):
        where = f"{path.name}: {key}[{n}]"
        frames = []
        for j, p in enumerate(np.atleast_1d(_field(tp, "p", where))):
            w = f"{where}.p[{j}]"
            A = np.atleast_2d(np.asarray(_field(p, "A", w), float))
            b = np.atleast_1d(np.asarray(_field(p, "b", w), float))
            if dim is not None:
                D = int(dim)
            elif _is_time_row_frame(A, b):
                D = A.shape[0] - 1
            else:
                D = A.shape[0]
            frames.append(_frame_from_file(A, b, D, w))
        out.append(frames)
    return out
