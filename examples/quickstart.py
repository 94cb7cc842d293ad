"""Quick start: learn valve turning from scripted demonstrations, run it in shared mode with a noisy,
delayed operator, and write the log, an HTML replay and plots (about 30 s).

    python3 examples/quickstart.py [--out out/quickstart]
"""

import argparse
from pathlib import Path

import numpy as np

from teleassist import TaskModel
from teleassist.scenarios import load_task
from teleassist.scenarios.runner import run_trial
from teleassist.viz.plots import plot_demonstrations, plot_log
from teleassist.viz.replay import static_html

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--out", default="out/quickstart")
out = Path(parser.parse_args().out)

task = load_task("valve_turn")
demos = task.demonstrations(8, np.random.default_rng(0))  # scripted, human-like, in varied scenes
model = TaskModel.fit(task, demos)  # TP-GMM seen from the robot and the valve frames
plot_demonstrations(demos, out / "demonstrations.png", model=model)

trial = run_trial(task, "shared", seed=3, condition="noisy_delayed", model=model)
m = trial.metrics
print(f"success: {m['success']}, valve turned {m['final_angle_deg']:.1f}° (target {m['target_deg']:.0f}°), "
      f"peak wrist force {m['peak_force']:.1f} N, operator authority share {m['authority_share']:.2f} m/s")
trial.log.save(out / "run.npz")
static_html(trial.log, out / "replay.html", fps=20)
plot_log(trial.log, out / "plots")
print(f"log, replay and plots in {out}/")
