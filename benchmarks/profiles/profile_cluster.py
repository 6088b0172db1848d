"""cProfile of one cluster end to end (reconstruct_cluster: co-part keypoints, factorization, pose search,
bundle adjustment, meshing, scoring) with the pipeline defaults on a 12-view 128 px cluster."""
import cProfile
import io
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from miner_core.bench.common import geometry_instances, geometry_world
from miner_core.features.backbones import resolve_backbone
from miner_core.recon.cluster_reconstruction import reconstruct_cluster
from miner_core.recon.optimize import ReconConfig

torch.set_num_threads(2)
tmp = Path(tempfile.mkdtemp())
scene = geometry_world(tmp)
inst = geometry_instances(scene, 1)[0]
ims = scene.images_of(inst.id)
(tmp / "c/images").mkdir(parents=True); (tmp / "c/masks").mkdir(parents=True)
for i in ims:
    shutil.copy(scene.path(i.file), tmp / "c/images")
    shutil.copy(scene.path(i.mask), tmp / "c/masks" / (Path(i.file).stem + ".png"))
backbone = sys.argv[1] if len(sys.argv) > 1 else "silhouette"
rb = resolve_backbone(backbone, None, Path("shapeminer-data/weights"), "cpu")
print("backbone", rb.backbone, rb.fallback)
pr = cProfile.Profile()
t0 = time.perf_counter()
pr.enable()
res = reconstruct_cluster(tmp / "c/images", tmp / "out", ReconConfig(device="cpu"), masks_dir=tmp / "c/masks", backbone=rb.backbone)
pr.disable()
print("wall", time.perf_counter() - t0)
print("timings", res.report.timings_s)
s = io.StringIO(); pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(45); print(s.getvalue()[:9000])
