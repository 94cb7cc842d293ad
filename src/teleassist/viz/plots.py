"""Figures of a run and of a learned model (matplotlib's Agg canvas: headless), saved as PNG.

Each function takes plain arrays (or the package's objects), draws one figure with a title, axis
labels with units and a legend, saves it to ``path`` and returns the path:

- :func:`plot_demonstrations`: the demonstrations seen from each frame (``X^(j) = A_j^-1 (zeta - b_j)``)
  with the TP-GMM's components in that frame, ``N(mu_k^(j), Sigma_k^(j))``, drawn as 2-sigma ellipses;
- :func:`plot_plan`: the planned distribution of each hand's position, mean and +-2 sigma tube, against
  the executed path, per axis over time;
- :func:`plot_stiffness`: the eigenvalues of each hand's 3x3 stiffness over time [N/m];
- :func:`plot_authority`: the operator's share of authority over time, link dropouts shaded;
- :func:`plot_valve`: the valve angle over time, with the target if known.

:func:`plot_log` makes every one of these a run's log has data for.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

from teleassist.errors import InputError
from teleassist.viz import logdata

__all__ = [
    "FIGSIZE",
    "DPI",
    "plot_demonstrations",
    "plot_plan",
    "plot_stiffness",
    "plot_authority",
    "plot_options",
    "plot_valve",
    "plot_log",
]

FIGSIZE = (9.0, 5.0)  # [in]
DPI = 100  # -> 900 x 500 px images
_AXES = ("x", "y", "z")
_HAND_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:brown")  # as in the replay


def _array(value: Any, name: str, ndim: int | Sequence[int] | None = None, finite: bool = True) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a numeric array, got {type(value).__name__}") from None
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if ndims is not None and arr.ndim not in ndims:
        raise InputError(f"{name}: expected {' or '.join(map(str, ndims))} dimensions, got shape {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf")
    return arr


def _time(t: Any, n: int | None = None, name: str = "t") -> np.ndarray:
    t = _array(t, name, 1)
    if t.size < 2:
        raise InputError(f"{name}: need at least 2 samples, got {t.size}")
    if n is not None and t.size != n:
        raise InputError(f"{name}: has {t.size} samples, the data has {n}")
    return t


def _figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """A figure on its own Agg canvas (no pyplot: the caller's backend and state are left alone)."""
    fig = Figure(figsize=FIGSIZE)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kwargs)
    return fig, axes


def _save(fig, path: str | os.PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    return out


def _hand_names(names: Sequence[str] | None, n: int) -> list[str]:
    if names is None:
        return [f"hand {i}" for i in range(n)]
    names = [str(x) for x in names]
    if len(names) != n:
        raise InputError(f"hand_names: {len(names)} names for {n} hands")
    return names


def _covariance_ellipse(mean2: np.ndarray, cov2: np.ndarray, n_sigma: float = 2.0, **kwargs) -> Ellipse:
    """The ``n_sigma`` contour of a 2-D Gaussian: semi-axes ``n_sigma sqrt(eig(Sigma))``."""
    eigval, eigvec = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    eigval = np.maximum(eigval, 0.0)
    angle = math.degrees(math.atan2(eigvec[1, 1], eigvec[0, 1]))  # direction of the largest axis
    width, height = 2 * n_sigma * math.sqrt(eigval[1]), 2 * n_sigma * math.sqrt(eigval[0])
    return Ellipse(mean2, width, height, angle=angle, **kwargs)


# --------------------------------------------------------------------------------------------------


def _demos_in_frames(demos: Any) -> tuple[list[list[np.ndarray]], np.ndarray | None]:
    """(per frame, per demo, (T, d) array) and the position indices if the demos say."""
    if isinstance(demos, np.ndarray) or (isinstance(demos, Sequence) and demos and isinstance(demos[0], np.ndarray)):
        arr = [_array(d, f"demos[{j}]", 3) for j, d in enumerate(demos)]  # per frame (M, T, d)
        return [[m for m in frame] for frame in arr], None
    demos = list(demos)
    if not demos:
        raise InputError("demos: empty")
    if not hasattr(demos[0], "frame_states"):
        raise InputError(
            "demos: expected teleassist.learn.Demonstration objects or an array (P, M, T, d) of states per frame"
        )
    n_frames = demos[0].n_frames
    per_frame = [[dm.frame_states(j) for dm in demos] for j in range(n_frames)]
    layout = getattr(demos[0], "layout", None)
    pos = None if layout is None else np.asarray(layout.position_index())
    return per_frame, pos


def plot_demonstrations(
    demos: Any,
    path: str | os.PathLike,
    model: Any = None,
    means: Any = None,
    covariances: Any = None,
    dims: tuple[int, int] | None = None,
    frame_names: Sequence[str] | None = None,
    title: str = "Demonstrations seen from each frame",
) -> Path:
    """Demonstrations in each frame's coordinates with the TP-GMM's 2-sigma ellipses.

    ``demos``: ``teleassist.learn.Demonstration`` objects (each seen from frame j as
    ``X^(j) = A_j^-1 (zeta - b_j)``) or an array ``(P, M, T, d)``. Model: a fitted
    ``teleassist.learn.TPGMM`` (``means (P, K, d)``, ``covariances (P, K, d, d)``) or a
    ``teleassist.assistant.TaskModel`` as ``model``, or the two arrays. ``dims``: the two state coordinates drawn (default the first two positions, e.g. the
    first hand's x and y [m]).
    """
    per_frame, pos = _demos_in_frames(demos)
    P = len(per_frame)
    if model is not None:
        if hasattr(model, "tpgmm"):  # a teleassist.assistant.TaskModel: its TP-GMM and frame names
            frame_names = frame_names or tuple(getattr(model, "frame_names", ()) or ()) or None
            model = model.tpgmm
        means, covariances = model.means, model.covariances
    if (means is None) != (covariances is None):
        raise InputError("plot_demonstrations: give both means and covariances (or a model)")
    if means is not None:
        means = _array(means, "means", 3)
        covariances = _array(covariances, "covariances", 4)
        if means.shape[0] != P or covariances.shape[:2] != means.shape[:2]:
            raise InputError(
                f"plot_demonstrations: means {means.shape} / covariances {covariances.shape} do not match {P} frames"
            )
    d = per_frame[0][0].shape[1]
    if dims is None:
        dims = tuple(pos[:2]) if pos is not None and len(pos) >= 2 else (0, 1)
    i, k = dims
    if not (0 <= i < d and 0 <= k < d and i != k):
        raise InputError(f"dims: expected two different state indices in 0..{d - 1}, got {dims}")
    names = list(frame_names) if frame_names is not None else [f"{j + 1}." for j in range(P)]
    layout = getattr(demos[0], "layout", None) if isinstance(demos, Sequence) and demos else None

    def coordinate(index: int) -> str:
        """'x' / 'right hand y' / 'ẋ' ... from the state layout, else 'state[i]'."""
        if layout is None:
            return f"state[{index}]"
        D, H = layout.dim, layout.n_hands
        block, rest = divmod(index, H * D)
        hand, axis = divmod(rest, D)
        name = ("x", "y", "z")[axis] if D <= 3 else f"q{axis}"
        name = name + "\u0307" if block == 1 else name  # dot above: a velocity
        return f"hand {hand + 1} {name}" if H > 1 else name

    def unit(index: int) -> str:
        if layout is None:
            return "m"
        return "m/s" if index >= layout.n_hands * layout.dim else "m"
    if len(names) != P:
        raise InputError(f"frame_names: {len(names)} names for {P} frames")
    fig, axes = _figure(1, P)
    cmap = matplotlib.colormaps["viridis"]
    for j, ax in enumerate(axes[0]):
        for m, X in enumerate(per_frame[j]):
            ax.plot(X[:, i], X[:, k], color="0.45", lw=0.8, alpha=0.8, label="demonstrations" if m == 0 else None)
            ax.plot(X[0, i], X[0, k], "o", color="0.2", ms=3, label="start" if m == 0 else None)
        if means is not None:
            K = means.shape[1]
            for c in range(K):
                color = cmap(c / max(K - 1, 1))
                ell = _covariance_ellipse(
                    means[j, c, [i, k]], covariances[j, c][np.ix_([i, k], [i, k])],
                    facecolor=(*color[:3], 0.25), edgecolor=color, lw=1.5,
                    label="TP-GMM components (2σ)" if c == 0 else None,
                )
                ax.add_patch(ell)
                ax.plot(*means[j, c, [i, k]], "+", color=color, ms=8)
        ax.set_title(f"seen from the {names[j]} frame")
        ax.set_xlabel(f"{coordinate(i)} in the {names[j]} frame [{unit(i)}]")
        ax.set_ylabel(f"{coordinate(k)} in the {names[j]} frame [{unit(k)}]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _shade_dropouts(ax, t: np.ndarray, link_up: np.ndarray | None, label: bool = True) -> None:
    """Shade the intervals where the operator link is down."""
    if link_up is None:
        return
    down = ~np.asarray(link_up, bool)
    if not down.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate(([0], down.astype(int), [0]))))
    for n, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        t_end = t[b] if b < t.size else t[-1]
        ax.axvspan(t[a], t_end, color="0.6", alpha=0.35, lw=0, label="link down" if (label and n == 0) else None)


def plot_plan(
    t: Any,
    mean: Any,
    std: Any | None,
    path: str | os.PathLike,
    executed: Any = None,
    hand_names: Sequence[str] | None = None,
    title: str = "Planned hand position (mean ± 2σ) and executed path",
) -> Path:
    """Per hand and axis: the plan's mean position and its ±2σ tube against the executed position.

    ``t (N,)`` [s]; ``mean (N, H, 3)`` [m] world frame; ``std (N, H, 3)`` [m] (or ``(N, H, 3, 3)``
    covariances [m²], whose diagonal is used; ``None`` when the run logged no spread: the mean alone
    is drawn); ``executed (N, H, 3)`` [m]. NaN rows (no plan) are gaps.
    """
    mean = _array(mean, "mean", 3, finite=False)
    n, H, D = mean.shape
    t = _time(t, n)
    if std is not None:
        std = _array(std, "std", (3, 4), finite=False)
        if std.ndim == 4:
            std = np.sqrt(np.clip(np.diagonal(std, axis1=2, axis2=3), 0.0, None))
        if std.shape != mean.shape:
            raise InputError(f"std: shape {std.shape}, expected {mean.shape} like mean")
        if np.any(std < 0):
            raise InputError("std: standard deviations must be >= 0")
    if executed is not None:
        executed = _array(executed, "executed", 3)
        if executed.shape != mean.shape:
            raise InputError(f"executed: shape {executed.shape}, expected {mean.shape} like mean")
    names = _hand_names(hand_names, H)
    fig, axes = _figure(D, H, sharex=True)
    for h in range(H):
        for a in range(D):
            ax = axes[a][h]
            m = mean[:, h, a]
            if std is not None:
                s = std[:, h, a]
                ax.fill_between(t, m - 2 * s, m + 2 * s, color=_HAND_COLORS[h % 4], alpha=0.25, lw=0, label="plan ±2σ")
            ax.plot(t, m, color=_HAND_COLORS[h % 4], lw=1.2, label="plan mean")
            if executed is not None:
                ax.plot(t, executed[:, h, a], color="k", lw=1.0, ls="--", label="executed")
            ax.set_ylabel(f"{_AXES[a] if a < 3 else a} [m]")
            ax.grid(True, alpha=0.3)
            if a == 0:
                ax.set_title(f"{names[h]} hand (world frame)")
            if a == D - 1:
                ax.set_xlabel("time [s]")
    axes[0][-1].legend(loc="upper right", fontsize=8)
    fig.suptitle(title if std is not None else title.replace(" (mean ± 2σ)", " (mean; no spread logged)"))
    fig.tight_layout()
    return _save(fig, path)


def plot_stiffness(
    t: Any,
    stiffness: Any,
    path: str | os.PathLike,
    hand_names: Sequence[str] | None = None,
    k_range: tuple[float, float] | None = None,
    title: str = "Hand stiffness: eigenvalues of K",
) -> Path:
    """Eigenvalues ``k_1 <= k_2 <= k_3`` [N/m] of each hand's stiffness ``K (N, H, 3, 3)`` over time.

    Low values: compliant directions (the demonstrations vary there), high: stiff. ``k_range``
    draws the robot's safe range [k_min, k_max] [N/m].
    """
    K = _array(stiffness, "stiffness", 4, finite=False)
    n, H = K.shape[:2]
    t = _time(t, n)
    valid = np.all(np.isfinite(K), axis=(2, 3))
    eig = np.full((n, H, K.shape[-1]), np.nan)
    if valid.any():
        sym = 0.5 * (K + np.swapaxes(K, -1, -2))
        eig[valid] = np.linalg.eigvalsh(sym[valid])
    names = _hand_names(hand_names, H)
    fig, axes = _figure(1, H, sharey=True)
    positive = eig[np.isfinite(eig)] > 0
    log_scale = positive.size > 0 and positive.all()
    for h, ax in enumerate(axes[0]):
        for i in range(eig.shape[-1]):
            ax.plot(t, eig[:, h, i], lw=1.3, label=f"k{i + 1}" + (" (most compliant)" if i == 0 else " (stiffest)" if i == eig.shape[-1] - 1 else ""))
        if k_range is not None:
            for value, text in zip(k_range, ("k_min", "k_max")):
                ax.axhline(value, color="0.4", ls=":", lw=1)
                ax.annotate(text, (t[0], value), textcoords="offset points", xytext=(2, 2), fontsize=8, color="0.3")
        if log_scale:
            ax.set_yscale("log")
        ax.set_title(f"{names[h]} hand")
        ax.set_xlabel("time [s]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("stiffness eigenvalue [N/m]")
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _authority_share(authority: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(N, H) operator share, and its (N, H) min/max over directions when given as 3x3 matrices."""
    if authority.ndim == 1:
        return authority[:, None], None, None
    if authority.ndim == 2:
        return authority, None, None
    if authority.ndim == 4 and authority.shape[-1] == authority.shape[-2]:
        # An arbitration matrix alpha per hand: its mean diagonal, and the range of its eigenvalues.
        share = np.trace(authority, axis1=2, axis2=3) / authority.shape[-1]
        valid = np.all(np.isfinite(authority), axis=(2, 3))
        lo = np.full(share.shape, np.nan)
        hi = np.full(share.shape, np.nan)
        if valid.any():
            ev = np.linalg.eigvals(authority[valid]).real
            lo[valid], hi[valid] = ev.min(axis=-1), ev.max(axis=-1)
        return share, lo, hi
    raise InputError(f"authority: expected shape (N,), (N, H) or (N, H, 3, 3), got {authority.shape}")


def plot_authority(
    t: Any,
    authority: Any,
    path: str | os.PathLike,
    link_up: Any = None,
    hand_names: Sequence[str] | None = None,
    title: str = "Authority given to the operator",
) -> Path:
    """The operator's share of authority over time (0: the model alone, 1: the operator alone).

    ``authority``: ``(N,)``, ``(N, H)``, or per-hand arbitration matrices ``alpha (N, H, 3, 3)``
    (``alpha = Sigma_op (Sigma_u + Sigma_op)^-1`` weighs the model; the operator's share is ``I - alpha``
    -- pass whichever the controller logs as the operator's share; its mean diagonal is drawn, with the
    range of its eigenvalues). ``link_up (N,)``: the intervals where it is False are shaded.
    """
    authority = _array(authority, "authority", (1, 2, 4), finite=False)
    n = authority.shape[0]
    t = _time(t, n)
    if link_up is not None:
        link_up = np.asarray(link_up).astype(bool).reshape(-1)
        if link_up.shape != (n,):
            raise InputError(f"link_up: shape {link_up.shape}, expected ({n},)")
    share, lo, hi = _authority_share(authority)
    H = share.shape[1]
    names = _hand_names(hand_names, H) if H > 1 or hand_names else ["operator"]
    fig, axes = _figure()
    ax = axes[0][0]
    _shade_dropouts(ax, t, link_up)
    for h in range(H):
        color = _HAND_COLORS[h % 4]
        label = f"{names[h]} hand" if H > 1 or hand_names else "operator's share"
        ax.plot(t, share[:, h], color=color, lw=1.5, label=label)
        if lo is not None:
            ax.fill_between(t, lo[:, h], hi[:, h], color=color, alpha=0.2, lw=0, label="range over directions" if h == 0 else None)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("operator's share of authority [0..1]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_options(
    t: Any,
    option_p: Any,
    path: str | os.PathLike,
    names: Sequence[str] | None = None,
    option: Any = None,
    engaged: Any = None,
    wanted: str | None = None,
    decide: float = 0.9,
    title: str = "Which option the operator wants (goal inference)",
) -> Path:
    """The posterior over the task's options over time: ``option_p (N, n)`` (each option's
    probability, 0..1), the option the assistant plans with ``option (N,)`` (index; a thick line
    along the top in that option's colour), ``engaged (N,)`` (False: no input, shaded), the
    decision threshold ``decide`` (dashed) and the ``wanted`` option named in the title."""
    option_p = _array(option_p, "option_p", 2, finite=False)
    n, k = option_p.shape
    t = _time(t, n)
    names = list(names) if names else [f"option {i}" for i in range(k)]
    fig, axes = _figure()
    ax = axes[0][0]
    if engaged is not None:
        free = ~np.asarray(engaged).astype(bool).reshape(-1)
        if free.shape == (n,):
            _shade_dropouts(ax, t, ~free)
    for i in range(k):
        ax.plot(t, option_p[:, i], color=_HAND_COLORS[i % 4], lw=1.5, label=f"p({names[i]})")
    if option is not None:
        option = np.asarray(option, float).reshape(-1)
        for i in range(k):
            ax.plot(t, np.where(option == i, 1.04, np.nan), color=_HAND_COLORS[i % 4], lw=5, solid_capstyle="butt",
                    label=f"planning with {names[i]}")
    ax.axhline(decide, color="0.4", ls="--", lw=1, label=f"decided ({decide:g})")
    ax.set_ylim(-0.05, 1.1)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("probability [0..1]")
    ax.set_title(title + (f"; wanted: {wanted}" if wanted else ""))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="center right", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_valve(
    t: Any,
    angle: Any,
    path: str | os.PathLike,
    target: float | None = None,
    name: str = "valve",
    title: str | None = None,
) -> Path:
    """The valve's angle [rad] (degrees on the right axis) over time, with the target angle if given."""
    angle = _array(angle, "angle", 1)
    t = _time(t, angle.size)
    fig, axes = _figure()
    ax = axes[0][0]
    ax.plot(t, angle, color="tab:red", lw=1.5, label=f"{name} angle")
    if target is not None:
        ax.axhline(float(target), color="k", ls="--", lw=1, label=f"target {float(target):.2f} rad")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("angle [rad]")
    secondary = ax.secondary_yaxis("right", functions=(np.degrees, np.radians))
    secondary.set_ylabel("angle [deg]")
    ax.set_title(title or f"{name.capitalize()} angle")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------------------------------


def _stiffness_range(header: Mapping) -> tuple[float, float] | None:
    """The robot's [k_min, k_max] [N/m]: the header's ``stiffness_range``, else the named robot's."""
    value = header.get("stiffness_range")
    if isinstance(value, Sequence) and len(value) == 2:
        return float(value[0]), float(value[1])
    robot = header.get("robot")
    name = robot.get("name") if isinstance(robot, Mapping) else robot
    if not isinstance(name, str):
        return None
    try:
        from teleassist.robot import load_robot

        return tuple(float(k) for k in load_robot(name).stiffness_range)
    except Exception:  # a log from elsewhere: the robot may not ship here
        return None


def _controlled(log: Any, value: np.ndarray, hands: Sequence[str], name: str) -> tuple[list[int], list[str]]:
    """Indices into ``hands`` and names of the hands a controller array covers (its axis 1)."""
    if value.ndim < 2:
        raise InputError(f"log array '{name}' has shape {value.shape}, expected (N, hands, ...)")
    if not hands:  # the log names no hands: the array's own
        return list(range(value.shape[1])), list(logdata.hand_names(log, value.shape[1]))
    index = logdata.controlled_hands(log, hands, value.shape[1], name)
    return index, [hands[i] for i in index]


def plot_log(log: Any, out_dir: str | os.PathLike, k_range: tuple[float, float] | None = None) -> list[Path]:
    """Every plot a run's log has data for, as PNGs in ``out_dir``; returns their paths.

    Reads ``t`` and, when present: the plan's mean hand position ``plan_target`` (or ``plan_mean``)
    with ``plan_std`` or ``plan_cov`` (N, h, 3[, 3]) [m] against ``hand_pos`` -> ``plan.png``;
    ``stiffness (N, h, 3, 3)`` [N/m] -> ``stiffness.png``; ``authority`` with ``link_up`` ->
    ``authority.png``; ``option_p (N, n)`` with ``option`` and the header's ``options`` ->
    ``options.png``; ``<name>_angle`` of each valve -> ``<name>_angle.png`` (target: the header's
    ``target_turn`` [rad] added to the initial angle). ``h`` hands: see :mod:`teleassist.viz.logdata`.
    """
    out = Path(out_dir)
    t = logdata.get(log, "t")
    if t is None:
        raise InputError("plot_log: the log has no time array 't'")
    header = logdata.header_of(log)
    written: list[Path] = []
    hand_pos = logdata.get(log, "hand_pos")
    n_hands = hand_pos.shape[1] if hand_pos is not None and hand_pos.ndim == 3 else len(header.get("hands") or [])
    hands = list(logdata.hand_names(log, n_hands))
    mean = logdata.get_any(log, "plan_mean")
    if mean is not None:
        spread = logdata.get_any(log, "plan_std")
        if spread is None:
            spread = logdata.get_any(log, "plan_cov")
        index, names = _controlled(log, mean, hands, "plan_target")
        executed = None if hand_pos is None else hand_pos[:, index]
        written.append(plot_plan(t, mean, spread, out / "plan.png", executed=executed, hand_names=names))
    stiffness = logdata.get(log, "stiffness")
    if stiffness is not None:
        if k_range is None:
            k_range = _stiffness_range(header)
        _, names = _controlled(log, stiffness, hands, "stiffness")
        written.append(plot_stiffness(t, stiffness, out / "stiffness.png", hand_names=names, k_range=k_range))
    authority = logdata.get(log, "authority")
    if authority is not None:
        names = _controlled(log, authority, hands, "authority")[1] if authority.ndim > 1 else None
        written.append(plot_authority(t, authority, out / "authority.png", link_up=logdata.get(log, "link_up"), hand_names=names))
    option_p = logdata.get(log, "option_p")
    if option_p is not None and option_p.ndim == 2:
        written.append(plot_options(t, option_p, out / "options.png", names=header.get("options"), option=logdata.get(log, "option"),
                                    engaged=logdata.get(log, "engaged"), wanted=header.get("option_wanted") or None))
    for key in logdata.keys_of(log):
        value = logdata.get(log, key)
        if key.endswith("_angle") and value is not None and value.ndim == 1:
            name = key[: -len("_angle")]
            turn = header.get("target_turn")
            target = None if turn is None else float(value[0]) + float(turn)
            written.append(plot_valve(t, value, out / f"{key}.png", target=target, name=name))
    return written
