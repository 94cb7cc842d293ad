"""The paper's method on pbdlib's real demonstrations: TP-GMM (K = 3) on DataWithDeriv01.mat, then the
multi-frame LQT as a distribution for the four new frame pairs of taskParams.mat, with samples
(a few seconds).

    python3 examples/pbdlib_lqt.py [--data ../shared/data/pbdlib] [--out out/pbdlib]
"""

import argparse
from pathlib import Path

import numpy as np

from teleassist.control import double_integrator, solve_lqt
from teleassist.learn import TPGMM, load_pbdlib, load_task_params, time_based
from teleassist.viz.plots import plot_demonstrations

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "pbdlib"))
parser.add_argument("--out", default="out/pbdlib")
args = parser.parse_args()
data, out = Path(args.data), Path(args.out)
if not (data / "DataWithDeriv01.mat").is_file():
    raise SystemExit(f"pbdlib data not found in {data} (give --data)")

demos = load_pbdlib(data / "DataWithDeriv01.mat")  # 4 demos, state [x; ẋ], 2 frames each
model = TPGMM(3, init="kbins", reg=1e-8).fit(demos)
print(f"EM: {model.n_iter} iterations, mean log-likelihood {model.log_likelihood[-1]:.3f}")
plot_demonstrations(demos, out / "demonstrations.png", model=model)

A, B = double_integrator(2, 0.01)
s = time_based(model, 200)
rng = np.random.default_rng(0)
for n, frames in enumerate(load_task_params(data / "taskParams.mat")):
    mu, Q = model.targets(frames, s)  # per-frame μ_s^(j), Q_s^(j) in the world
    start = demos[0].states[0].copy()
    start[:2] = frames[0].b[:2]  # start at the first frame's origin
    plan = solve_lqt(mu, Q, 1e-3, start, A, B)
    u, zeta = plan.sample(5, rng)
    goal = frames[1].b[:2]
    print(f"new situation {n}: plan ends {np.linalg.norm(plan.zeta[-1, :2] - goal):.3f} from frame 2's origin; "
          f"σ of the end point {np.sqrt(np.trace(plan.Sigma_zeta[-1][:2, :2])):.3f}; "
          f"5 samples end within {np.linalg.norm(zeta[:, -1, :2] - plan.zeta[-1, :2], axis=1).max():.3f} of the mean")
