"""Profile one reconstruct() (grid field, 800 iters, 12 views at 128 px, true cameras frozen) with
torch.profiler; prints the top operators by self CPU time."""
import tempfile
import time
from pathlib import Path

import torch

from miner_core.bench.common import geometry_instances, geometry_world
from miner_core.io.images import read_mask
from miner_core.recon.optimize import ReconConfig, reconstruct

torch.set_num_threads(2)
tmp = Path(tempfile.mkdtemp())
scene = geometry_world(tmp)
inst = geometry_instances(scene, 1)[0]
ims = scene.images_of(inst.id)
masks = [read_mask(scene.path(i.mask)) for i in ims]
cams = [scene.camera(i) for i in ims]
cfg = ReconConfig()
t0 = time.perf_counter(); res = reconstruct(masks, cams, cfg); print("wall", time.perf_counter() - t0, "loss", res.losses[-1])
from torch.profiler import ProfilerActivity, profile

with profile(activities=[ProfilerActivity.CPU]) as prof:
    reconstruct(masks, cams, ReconConfig(iters=200))
print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
