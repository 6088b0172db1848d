"""Foreground masks (registry ``MASKERS``): provided, u2net, u2netp, isnet, isnet-medium, isnet-small,
saliency, grabcut.

  - ``u2net`` / ``u2netp`` (default ``u2net``): U^2-Net (Qin et al., Pattern Recognition 2020) as rembg
    distributes it (Apache-2.0), installed by ``shapeminer models fetch``; rembg's preprocessing (the image
    divided by its maximum, ImageNet mean and std, resized to 320 x 320), the fused map min-max normalised,
    resized back and thresholded at 0.5.
  - ``isnet-medium`` / ``isnet-small``: IS-Net as IMG.LY's ``@imgly/background-removal-data`` ships it
    (AGPL-3.0: opt-in), with the IS-Net preprocessing below.
  - ``provided``: a folder of masks matched by file stem (``<stem>.png``, object = nonzero).
  - ``isnet``: IS-Net (Qin et al., "Highly Accurate Dichotomous Image Segmentation", ECCV 2022) as ONNX
    through onnxruntime. The model file is ``isnet-general-use.onnx`` as distributed by the rembg project
    (exported from the official DIS weights, github.com/xuebinqin/DIS); its path is the setting
    ``SHAPEMINER_ISNET_MODEL``. Preprocessing follows rembg's DIS session: RGB resized to 1024 x 1024,
    scaled to [0, 1], minus (0.485, 0.456, 0.406), divided by 1; the first output's first channel is
    min-max normalised, resized back and thresholded at 0.5.
  - ``saliency``: the backbone's CLS-attention saliency, upsampled, seeds GrabCut (probable foreground
    where saliency > 0.5, probable background elsewhere, the image border definite background).
  - ``grabcut``: classical GrabCut from a centre prior (a rectangle inset by ``margin`` of each side).

An image that carries its own cut-out (transparency: :func:`~miner_core.io.images.cutout_mask`) takes it as
its mask instead of the method's (``source`` "alpha" in :class:`MaskOutcome`), unless a mask folder is
provided; ``SHAPEMINER_CUTOUT_MASKS=false`` turns this off.

Every mask is checked: an empty or near-full mask is refused with a reason (:func:`check_mask`), which
the caller records for the image instead of using it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError, WeightsMissingError
from miner_core.io.images import masks_by_stem, read_mask
from miner_core.registry import Registry

DEFAULT_MASK_METHOD = "u2net"  # chosen by IoU on real photos and a synthetic world (benchmarks/real.md)
MIN_FRACTION = 0.005
MAX_FRACTION = 0.95


class Masker(Protocol):
    """A mask method: (H, W, 3) uint8 RGB image and its file name -> (H, W) bool foreground."""

    name: str

    def __call__(self, image: NDArray[np.uint8], file: str) -> NDArray[np.bool_]: ...


MASKERS: Registry[Callable[..., Masker]] = Registry("mask method")


@dataclass(frozen=True)
class MaskOutcome:
    """The mask of one image, or None with the reason it was refused; ``source`` is the mask method's name,
    or "alpha" when the image's own cut-out gave it."""

    file: str
    mask: NDArray[np.bool_] | None
    reason: str | None = None
    source: str = ""


def check_mask(
    mask: NDArray[np.bool_], min_fraction: float = MIN_FRACTION, max_fraction: float = MAX_FRACTION
) -> str | None:
    """None when usable, else why not: empty, or covering nearly all of the image."""
    frac = float(np.mean(mask)) if mask.size else 0.0
    if frac < min_fraction:
        return f"mask is empty or nearly so ({100 * frac:.2f} % of the image)"
    if frac > max_fraction:
        return f"mask covers nearly the whole image ({100 * frac:.1f} %)"
    return None


def compute_mask(
    masker: Masker | None, image: NDArray[np.uint8], file: str, cutout: NDArray[np.bool_] | None = None
) -> MaskOutcome:
    """The image's ``cutout`` when given (its alpha), else ``masker``'s mask, checked; a mask of the wrong size
    is an error naming the file. ``masker`` may be None only with a cutout (a folder of cut-outs needs no
    mask model)."""
    if cutout is not None:
        m, source = np.asarray(cutout, dtype=bool), "alpha"
    elif masker is not None:
        m, source = np.asarray(masker(image, file), dtype=bool), masker.name
    else:
        raise InputError(file, "no mask method to compute its mask with, and no cut-out")
    if m.shape != image.shape[:2]:
        raise InputError(file, f"mask is {m.shape[1]}x{m.shape[0]} but the image is {image.shape[1]}x{image.shape[0]}")
    reason = check_mask(m)
    return MaskOutcome(file, None if reason else m, reason, source)


@MASKERS.register("provided")
class ProvidedMasks:
    """Masks read from ``folder`` by file stem."""

    name = "provided"

    def __init__(self, folder: Path | None = None, **_: Any) -> None:
        if folder is None:
            raise InputError("--masks", "the provided mask method needs a mask folder")
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "mask folder not found")

    def __call__(self, image: NDArray[np.uint8], file: str) -> NDArray[np.bool_]:
        path = masks_by_stem([Path(file)], self.folder)[0]
        m = read_mask(path)
        if m.shape != image.shape[:2]:
            raise InputError(
                path, f"mask is {m.shape[1]}x{m.shape[0]} but its image is {image.shape[1]}x{image.shape[0]}"
            )
        return m


def _grabcut(
    image: NDArray[np.uint8], init: NDArray[np.uint8], iters: int, rect: tuple[int, int, int, int] | None
) -> NDArray[np.bool_]:
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    mask = init.copy()
    if rect is not None:
        cv2.grabCut(bgr, mask, rect, bgd, fgd, iters, cv2.GC_INIT_WITH_RECT)
    else:
        cv2.grabCut(bgr, mask, (0, 0, 0, 0), bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)
    return np.asarray((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD))


@MASKERS.register("grabcut")
class GrabCutMasks:
    """GrabCut from a centre prior: the rectangle inset by ``margin`` of the width and height."""

    name = "grabcut"

    def __init__(self, margin: float = 0.05, iterations: int = 5, **_: Any) -> None:
        if not 0 <= margin < 0.5:
            raise InputError("margin", f"must be in [0, 0.5), got {margin}")
        self.margin, self.iterations = margin, iterations

    def __call__(self, image: NDArray[np.uint8], file: str) -> NDArray[np.bool_]:
        h, w = image.shape[:2]
        x0, y0 = max(1, round(self.margin * w)), max(1, round(self.margin * h))
        rect = (x0, y0, w - 2 * x0, h - 2 * y0)
        return _grabcut(image, np.zeros((h, w), np.uint8), self.iterations, rect)


@MASKERS.register("saliency")
class SaliencyMasks:
    """Backbone CLS-attention saliency refined by GrabCut (``backbone`` implements the Backbone protocol)."""

    name = "saliency"

    def __init__(self, backbone: Any = None, iterations: int = 5, threshold: float = 0.5, **_: Any) -> None:
        if backbone is None:
            raise InputError("backbone", "the saliency mask method needs a backbone")
        self.backbone, self.iterations, self.threshold = backbone, iterations, threshold

    def __call__(self, image: NDArray[np.uint8], file: str) -> NDArray[np.bool_]:
        import torch

        from miner_core.features.preprocess import to_tensor

        h, w = image.shape[:2]
        size = self.backbone.image_size
        # saliency on the whole image (resized, not cropped, so that it covers every pixel)
        x = to_tensor([np.asarray(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA))])
        with torch.inference_mode():
            sal = self.backbone.cls_saliency(x)[0].float().cpu().numpy()
        sal = cv2.resize(sal.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        init = np.where(sal > self.threshold, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
        init[0, :] = init[-1, :] = init[:, 0] = init[:, -1] = cv2.GC_BGD
        if not (init == cv2.GC_PR_FGD).any():
            return np.zeros((h, w), bool)
        return _grabcut(image, init, self.iterations, None)


class OnnxSaliencyMasks:
    """A salient-object model run as ONNX through onnxruntime: the image resized to ``input_size`` square,
    divided by its maximum, minus ``mean``, divided by ``std`` (rembg's preprocessing), NCHW float32 in; the
    first output's first channel (the fused map) min-max normalised, resized back (bilinear) and thresholded.

    Subclasses set the model's name, size and normalisation. A subclass with a ``pretrained`` entry runs
    ``<weights_dir>/<that entry's file>`` (:mod:`miner_core.pretrained.catalog`; ``shapeminer models fetch``) when
    ``weights_dir`` is given; otherwise (and for ``isnet``) the file ``model``.
    """

    name = "onnx"
    input_size = 320
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    pretrained: str | None = None  # the miner_core.pretrained.catalog entry whose file it runs

    def __init__(
        self,
        model: Path | None = None,
        device: str = "cpu",
        threshold: float = 0.5,
        weights_dir: Path | None = None,
        **_: Any,
    ) -> None:
        model = self._model_file(model, weights_dir)
        import onnxruntime as ort

        providers = (
            ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.startswith("cuda") else ["CPUExecutionProvider"]
        )
        available = set(ort.get_available_providers())
        try:
            self.session = ort.InferenceSession(str(model), providers=[p for p in providers if p in available])
        except Exception as e:  # onnxruntime raises its own exception types for a bad file
            raise InputError(model, f"not a loadable ONNX model ({e})") from None
        self.model_file = Path(model)
        self.input_name = self.session.get_inputs()[0].name
        self.threshold = threshold

    def _model_file(self, model: Path | None, weights_dir: Path | None) -> Path:
        if self.pretrained is not None and weights_dir is not None:
            from miner_core.pretrained.catalog import installed_path

            found = installed_path(self.pretrained, Path(weights_dir))
            if found.is_file():
                return found
            raise WeightsMissingError(
                f"{self.name} model not found at {found}: run `shapeminer models fetch {self.pretrained}`"
            )
        if model is None or not Path(model).is_file():
            raise WeightsMissingError(f"{self.name} model not found at {model}")
        return Path(model)

    def predict(self, image: NDArray[np.uint8]) -> NDArray[np.float32]:
        """(H, W, 3) uint8 RGB -> (H, W) float32 foreground probability in [0, 1]."""
        h, w = image.shape[:2]
        r = cv2.resize(image, (self.input_size, self.input_size), interpolation=cv2.INTER_LINEAR)
        x = np.asarray(r, np.float32) / max(float(r.max()), 1e-6)
        x = np.asarray((x - np.array(self.mean, np.float32)) / np.array(self.std, np.float32), np.float32)
        out = self.session.run(None, {self.input_name: x.transpose(2, 0, 1)[None].astype(np.float32)})[0]
        pred = np.asarray(out, np.float32)[0, 0]
        lo, hi = float(pred.min()), float(pred.max())
        pred = (pred - lo) / (hi - lo) if hi > lo else np.zeros_like(pred)
        return np.asarray(cv2.resize(pred, (w, h), interpolation=cv2.INTER_LINEAR), np.float32)

    def __call__(self, image: NDArray[np.uint8], file: str) -> NDArray[np.bool_]:
        return np.asarray(self.predict(image) > self.threshold)


@MASKERS.register("isnet")
class ISNetMasks(OnnxSaliencyMasks):
    """IS-Net from the file ``model`` (the setting ``SHAPEMINER_ISNET_MODEL``; module docstring)."""

    name = "isnet"
    input_size = 1024
    std = (1.0, 1.0, 1.0)

    def _model_file(self, model: Path | None, weights_dir: Path | None) -> Path:
        if model is None or not Path(model).is_file():
            raise WeightsMissingError(
                f"IS-Net model not found at {model}: download isnet-general-use.onnx (rembg releases, from the "
                "DIS project) and set SHAPEMINER_ISNET_MODEL to its path, or use `shapeminer models fetch` for "
                "u2net / u2netp"
            )
        return Path(model)


@MASKERS.register("u2net")
class U2NetMasks(OnnxSaliencyMasks):
    """U^2-Net (Qin et al. 2020), rembg's ``u2net.onnx``: 320 x 320, ImageNet mean and std."""

    name = "u2net"
    pretrained = "u2net"


@MASKERS.register("u2netp")
class U2NetpMasks(OnnxSaliencyMasks):
    """U^2-Netp, the small U^2-Net, rembg's ``u2netp.onnx``: 320 x 320, ImageNet mean and std."""

    name = "u2netp"
    pretrained = "u2netp"


@MASKERS.register("isnet-medium")
class ISNetMediumMasks(OnnxSaliencyMasks):
    """IS-Net as IMG.LY ships it (``medium``; AGPL-3.0, opt-in), with the IS-Net preprocessing."""

    name = "isnet-medium"
    pretrained = "isnet-medium"
    input_size = 1024
    std = (1.0, 1.0, 1.0)


@MASKERS.register("isnet-small")
class ISNetSmallMasks(ISNetMediumMasks):
    """IS-Net as IMG.LY ships it (``small``; AGPL-3.0, opt-in), with the IS-Net preprocessing."""

    name = "isnet-small"
    pretrained = "isnet-small"


def make_masker(name: str, **options: Any) -> Masker:
    """The mask method ``name`` built with ``options`` (each takes the ones it needs); an unknown name
    raises UnknownNameError listing the valid ones."""
    masker: Masker = MASKERS.get(name)(**options)
    return masker


@dataclass(frozen=True)
class ResolvedMasker:
    """The mask method to use and the fallback taken to get it (None when it is the one asked for)."""

    masker: Masker
    fallback: Any  # miner_core.features.backbones.Fallback | None


def resolve_masker(name: str, strict: bool = False, fallback: str = "grabcut", **options: Any) -> ResolvedMasker:
    """Build mask method ``name``; when its model is missing (IS-Net), fall back to ``fallback`` with a
    logged warning and a recorded :class:`~miner_core.features.backbones.Fallback`, unless ``strict``."""
    import logging

    from miner_core.features.backbones import Fallback

    try:
        return ResolvedMasker(make_masker(name, **options), None)
    except WeightsMissingError as e:
        if strict or name == fallback:
            raise
        logging.getLogger(__name__).warning("mask method %s unavailable (%s); falling back to %s", name, e, fallback)
        return ResolvedMasker(make_masker(fallback, **options), Fallback("masks", name, fallback, str(e)))
