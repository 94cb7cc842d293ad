"""teleassist.learn: demonstrations, GMM / TP-GMM learning and state sequences.

``load_pbdlib(path) -> list[Demonstration]``, ``TPGMM(K, init="kbins", reg=1e-8).fit(demos)``,
``model.in_world(frames)``, ``model.targets(frames, s)``, ``sequence.time_based(model, T)``,
``DurationModel.fit(model)``.
"""

from __future__ import annotations

from . import sequence
from .demos import Demonstration, align, derivatives, load_pbdlib, load_task_params
from .gmm import GMM, gmr
from .sequence import DurationModel, TimeModel, normalized_sequence, time_based
from .tpgmm import TPGMM

__all__ = [
    "GMM",
    "TPGMM",
    "Demonstration",
    "DurationModel",
    "TimeModel",
    "align",
    "derivatives",
    "gmr",
    "load_pbdlib",
    "load_task_params",
    "normalized_sequence",
    "sequence",
    "time_based",
]
