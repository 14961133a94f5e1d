"""What rendering one frame set of the simulated box costs (5 and 10 views, 640x480)."""
import time

import numpy as np

from appliance.sim import Simulator
from appliance.sim.motion import BeanDrop
from appliance.sim.rigs import sim_rig

for arrays in (["left"], ["left", "right"]):
    sim = Simulator(sim_rig(arrays))
    clip = BeanDrop(seed=0)
    sim.render(clip.scene(1.0))  # warm-up: shader compile, texture upload
    ms = []
    for i in range(30):
        t0 = time.perf_counter()
        sim.render(clip.scene(1.0 + i / 30))
        ms.append((time.perf_counter() - t0) * 1e3)
    print(f"{len(sim.rig):2d} views: render + ground truth {np.median(ms):.1f} ms median, "
          f"{np.percentile(ms, 99):.1f} ms p99 per frame set ({np.median(ms) / len(sim.rig):.1f} ms a view)")
