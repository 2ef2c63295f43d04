"""Monocular depth backends: relative depth maps of video frames, and their choice from options.

A backend turns RGB frames into per-pixel *relative* depth maps at full frame resolution. Relative
means known only up to an affine map (scale and shift), so the depth stage calibrates every map
against the keyboard, whose geometry is known (see :mod:`pandora_data.vision.depth_fit`).

Backends:
    ``plane``           no network, no weights: the depth stage uses MediaPipe's landmark depth and
                        the key-top plane alone (:func:`resolve` returns None for it).
    ``depth-anything``  ``transformers``' ``DepthAnythingForDepthEstimation`` with its image
                        processor, loaded offline from a local directory (``from_pretrained(dir,
                        local_files_only=True)``). Its output is relative *inverse* depth
                        (disparity): larger is nearer the camera.
    ``auto``            depth-anything when weights are given, else plane.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.errors import PandoraError

WEIGHTS_ENV = "PANDORA_DEPTH_WEIGHTS"
BACKENDS = ("auto", "plane", "depth-anything")
DEFAULT_BATCH = 4
_WEIGHT_FILES = ("config.json",)  # what a from_pretrained directory must hold at least


def _torch_device(device: str) -> str:
    """``auto`` -> ``cuda`` when a GPU is usable, else ``cpu``; anything else is passed through."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PandoraError(f"depth.device={device!r} but no CUDA GPU is available; "
                           "use depth.device=auto or cpu")
    return device


@dataclass
class DepthAnythingBackend:
    """Depth Anything (v1/v2 relative) through ``transformers``, from a local directory.

    Attributes:
        weights: directory written by ``save_pretrained`` (model config + weights and
            ``preprocessor_config.json``).
        device: torch device string ("cpu", "cuda", "cuda:1", or "auto").
        batch: frames per forward pass.
    """

    weights: Path
    device: str = "auto"
    batch: int = DEFAULT_BATCH
    name: str = "depth-anything"
    # Depth Anything's relative head predicts disparity: larger values are nearer the camera.
    is_disparity: bool = True

    def __post_init__(self) -> None:
        self.weights = Path(self.weights).expanduser()
        if self.batch < 1:
            raise PandoraError(f"depth.batch must be >= 1, got {self.batch}")
        missing = [f for f in _WEIGHT_FILES if not (self.weights / f).is_file()]
        if not self.weights.is_dir() or missing:
            raise PandoraError(
                f"depth weights {self.weights}: not a transformers model directory (needs "
                f"{', '.join(_WEIGHT_FILES)} and weights); set depth.weights or ${WEIGHTS_ENV} "
                "to a Depth Anything directory saved with save_pretrained"
            )
        self._model: Any = None
        self._processor: Any = None
        self.device = _torch_device(self.device)

    def load(self) -> DepthAnythingBackend:
        """Loads the processor and model (offline, from :attr:`weights` only); returns self."""
        if self._model is not None:
            return self
        try:
            import torch  # noqa: F401 - fail early with the extra's name if missing
            from transformers import AutoImageProcessor, DepthAnythingForDepthEstimation
            from transformers.utils import logging as hf_logging
        except ImportError:
            raise PandoraError("the depth-anything backend needs transformers: "
                               "pip install 'pandora[depth]' (or use depth.backend=plane)") from None
        hf_logging.disable_progress_bar()
        try:
            self._processor = AutoImageProcessor.from_pretrained(
                str(self.weights), local_files_only=True)
            model = DepthAnythingForDepthEstimation.from_pretrained(
                str(self.weights), local_files_only=True)
        except (OSError, ValueError, KeyError) as e:
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise PandoraError(f"depth weights {self.weights}: cannot load Depth Anything "
                               f"({first})") from None
        self._model = model.to(self.device).eval()
        return self

    def predict(self, frames: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Relative disparity maps of RGB frames, at each frame's own resolution.

        Args:
            frames: (H, W, 3) uint8 RGB images (any sizes).

        Returns:
            One (H, W) float32 map per frame; larger = nearer (disparity, arbitrary affine units).
        """
        import torch

        self.load()
        out: list[np.ndarray] = []
        for i in range(0, len(frames), self.batch):
            chunk = list(frames[i:i + self.batch])
            sizes = {f.shape[:2] for f in chunk}
            if len(sizes) > 1:  # the processor stacks a batch, so sizes must match
                for f in chunk:
                    out.extend(self.predict([f]))
                continue
            h, w = chunk[0].shape[:2]
            inputs = self._processor(images=chunk, return_tensors="pt")
            pixel_values = inputs["pixel_values"].to(self.device)
            with torch.inference_mode():
                pred = self._model(pixel_values=pixel_values).predicted_depth  # (B, h', w')
                # Back to full frame resolution, so maps index with full-resolution pixels.
                full = torch.nn.functional.interpolate(pred[:, None].float(), size=(h, w),
                                                       mode="bilinear", align_corners=False)
            out.extend(m for m in full[:, 0].cpu().numpy().astype(np.float32))
        return out


def resolve(backend: str = "auto", weights: str | Path | None = None, device: str = "auto",
            batch: int = DEFAULT_BATCH) -> DepthAnythingBackend | None:
    """The depth backend the options ask for; None means the weight-free ``plane`` backend.

    Args:
        backend: "auto", "plane" or "depth-anything".
        weights: local model directory; falls back to ``$PANDORA_DEPTH_WEIGHTS``.
        device: torch device or "auto".
        batch: frames per forward pass.

    Raises:
        PandoraError: an unknown backend, or depth-anything asked for without usable weights.
    """
    if backend not in BACKENDS:
        raise PandoraError(f"depth.backend={backend!r} is unknown; use one of {', '.join(BACKENDS)}")
    weights = weights or os.environ.get(WEIGHTS_ENV) or None
    if backend == "plane" or (backend == "auto" and not weights):
        return None
    if not weights:
        raise PandoraError(f"depth.backend=depth-anything needs weights: set depth.weights=DIR or "
                           f"${WEIGHTS_ENV} (or use depth.backend=plane)")
    return DepthAnythingBackend(weights=Path(weights), device=device, batch=int(batch))
