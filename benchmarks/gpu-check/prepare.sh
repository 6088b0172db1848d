#!/usr/bin/env bash
# Prepares the device check of issue 17 on this (CPU) machine: run from the repository root after `make install`.
# Writes three folders that git ignores (.gitignore) and the device call carries:
#   .whl/          the wheels of the packages the GPU image lacks (Python 3.12, x86-64), at this venv's versions;
#   .gpu-weights/  the DINOv2-initialised backbone's converted weights in float16 (42 MiB: the float32 file is 84);
#   .gpu-previous/ miner_core at the speed bench's previous revision (the device copy has no .git).
# Then, through the device tool: command `bash benchmarks/gpu-check/run.sh`, carry
# [".whl", ".gpu-weights", ".gpu-previous"], timeout_s 540 (see benchmarks/gpu-check/README.md).
set -euo pipefail
PY=${PY:-.venv/bin/python}
rm -rf .whl .gpu-weights .gpu-previous
pkgs=()
for p in pydantic pydantic-core pydantic-settings annotated-types typing-inspection python-dotenv trimesh manifold3d rtree; do
  pkgs+=("$p==$("$PY" -m pip show "$p" | sed -n 's/^Version: //p')")
done
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "${pkgs[@]}"
mkdir -p .gpu-weights
"$PY" - <<'PYEOF'
import torch
from miner_core.settings import get_settings

src = get_settings().weights_dir / "dinov2_vits14_focus.pth"
sd = torch.load(src, map_location="cpu", weights_only=True)
torch.save({k: v.half() for k, v in sd.items()}, ".gpu-weights/dinov2_vits14_focus.pth")
PYEOF
rev=$("$PY" -c "import os; from miner_core.bench.speed import PREVIOUS_REVISION as r; print(os.environ.get('SHAPEMINER_SPEED_PREVIOUS', r))")
mkdir -p .gpu-previous && git archive "$rev" miner_core | tar -x -C .gpu-previous
du -sh .whl .gpu-weights .gpu-previous
