"""teleassist.viz: what a user sees of a run.

- :mod:`~teleassist.viz.replay`: ``static_html(log, path, fps=30)`` writes a self-contained HTML
  replay (meshcat, built without a server); ``LiveViewer`` is an opt-in live view whose meshcat
  server is always stopped.
- :mod:`~teleassist.viz.plots`: ``plot_log(log, out_dir)`` saves every plot a log has data for;
  ``plot_demonstrations(demos, path, model=...)`` shows the demonstrations and the TP-GMM per frame.
- :mod:`~teleassist.viz.demo`: ``demo_log(robot)``, a made-up run to try both without a controller.
"""

from .plots import plot_authority, plot_demonstrations, plot_log, plot_plan, plot_stiffness, plot_valve
from .replay import LiveViewer, render_html, scene_from_log, static_html

__all__ = [
    "LiveViewer",
    "plot_authority",
    "plot_demonstrations",
    "plot_log",
    "plot_plan",
    "plot_stiffness",
    "plot_valve",
    "render_html",
    "scene_from_log",
    "static_html",
]
