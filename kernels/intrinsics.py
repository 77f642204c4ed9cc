"""Camera intrinsics as plain data: :class:`PinholeCamera`, without importing torch.

Session manifests, calibration files and configs carry a camera; reading and checking them
(``tensorpipe check``, the recorder) must not pay for torch and kornia. The tensor methods
(:meth:`PinholeCamera.matrix`, :meth:`PinholeCamera.distortion_tensor`) import torch when they run;
projection and deprojection of points live in :mod:`kernels.camera`, which re-exports this class.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:
    import torch
    from torch import Tensor

#: Thesis (section 4.3) Kinect v2 depth intrinsics: f = 364.26 px, principal point (255.89, 201.82).
THESIS_KINECT_V2 = dict(fx=364.26, fy=364.26, cx=255.89, cy=201.82, width=512, height=424)


#: the largest image side a camera may declare, in pixels
MAX_IMAGE_SIDE = 65536


def _is_real(value: Any) -> bool:
    """A finite real number (Python or NumPy), not a boolean; a 400-digit integer is not one."""
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics of one image.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (column, row), origin at the top-left pixel centre.
        width, height: image size in pixels.
        distortion: Brown-Conrady coefficients ``(k1, k2, p1, p2, k3)`` in OpenCV's order; all zero
            for the Kinect's registered (already undistorted) frame.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        # Values come from manifests and YAML files: a boolean or a string of digits is refused, not
        # coerced, and each value must be a plausible camera's (a focal length of 1e9 px would give
        # positions of 1e8 m without any error downstream).
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (_is_real(value) and float(value).is_integer() and 1 <= value <= MAX_IMAGE_SIDE):
                raise ValueError(f"camera {name} must be a whole number of pixels in [1, {MAX_IMAGE_SIDE}], got {value!r}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        side = max(self.width, self.height)
        for name in ("fx", "fy"):
            value = getattr(self, name)
            # 0.01..1000 image sides: fields of view from about 179 degrees down to 0.06 degrees.
            if not (_is_real(value) and math.isfinite(value) and 0.01 * side <= value <= 1000.0 * side):
                raise ValueError(f"camera {name} must be a number of pixels in [{0.01 * side:g}, {1000.0 * side:g}] "
                                 f"for a {self.width}x{self.height} image, got {value!r}")
        for name, size in (("cx", self.width), ("cy", self.height)):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value) and -size <= value <= 2 * size):
                raise ValueError(f"camera {name} must be a number of pixels in [{-size}, {2 * size}], got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if isinstance(self.distortion, (str, bytes)) or not all(_is_real(d) for d in self.distortion):
            raise ValueError(f"distortion must be a list of numbers, got {self.distortion!r}")
        distortion = tuple(float(d) for d in self.distortion)
        if len(distortion) not in (4, 5, 8, 12, 14) or not all(math.isfinite(d) for d in distortion):
            raise ValueError(
                f"distortion must be 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {self.distortion!r}"
            )
        object.__setattr__(self, "distortion", distortion)

    # ------------------------------------------------------------------ construction
    @classmethod
    def thesis_kinect_v2(cls) -> "PinholeCamera":
        """The thesis' Kinect v2 depth intrinsics (no distortion)."""
        return cls(**THESIS_KINECT_V2)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PinholeCamera":
        """From a manifest / config mapping with keys fx, fy, cx, cy, width, height[, distortion]."""
        known = {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown camera keys {sorted(unknown)}; expected {sorted(known)}")
        missing = {"fx", "fy", "cx", "cy", "width", "height"} - set(data)
        if missing:
            raise ValueError(f"camera is missing {sorted(missing)}")
        kwargs = {k: data[k] for k in known if k in data and data[k] is not None}
        if "distortion" in kwargs:
            if not isinstance(kwargs["distortion"], (list, tuple)):
                raise ValueError(f"camera distortion must be a list of numbers, got {kwargs['distortion']!r}")
            kwargs["distortion"] = tuple(kwargs["distortion"])
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["distortion"] = list(self.distortion)
        return data

    # ------------------------------------------------------------------ tensors
    @property
    def has_distortion(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    def matrix(self, dtype: "torch.dtype | None" = None, device: "torch.device | str | None" = None) -> "Tensor":
        """``(3, 3)`` intrinsic matrix K (float64 unless ``dtype``)."""
        import torch  # here: reading a manifest (``tensorpipe check``) never needs torch

        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype or torch.float64, device=device
        )

    def distortion_tensor(self, dtype: "torch.dtype | None" = None, device: "torch.device | str | None" = None) -> "Tensor":
        """``(N,)`` distortion coefficients in OpenCV order (float64 unless ``dtype``)."""
        import torch

        return torch.tensor(self.distortion, dtype=dtype or torch.float64, device=device)

    def scaled(self, factor_x: float, factor_y: float | None = None) -> "PinholeCamera":
        """The same camera for an image resized by ``factor`` (e.g. 1920x1080 colour to a crop scale)."""
        factor_y = factor_x if factor_y is None else factor_y
        return PinholeCamera(
            fx=self.fx * factor_x, fy=self.fy * factor_y,
            cx=(self.cx + 0.5) * factor_x - 0.5, cy=(self.cy + 0.5) * factor_y - 0.5,
            width=round(self.width * factor_x), height=round(self.height * factor_y), distortion=self.distortion,
        )
