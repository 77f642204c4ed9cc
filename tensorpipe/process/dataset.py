"""A torch ``Dataset`` over processed sessions (OUT folders of ``tensorpipe process``).

Two kinds of items:

- ``"frames"``: windows of ``window`` consecutive *session frames* from keypoints3d.npz: the 2D
  input and its 3D lifting (for learning 2D -> 3D, or from keypoints to hand pose).
- ``"trajectory"``: windows of ``window`` consecutive samples of the output trajectories (both
  hands, from the CSVs, with the gripper columns ``aperture`` / ``grasp`` where the CSVs have them),
  for learning motion.

Windows never cross a session boundary; the index runs over all sessions in the order given.

Missing values. By default (``fill=0.0``) every missing number is replaced by ``fill`` and a mask
says which entries are real (``valid``, ``aperture_valid``, ``grasp_valid``, ``raw_valid``, ...):
a learner multiplies its loss by the mask and never meets a NaN. ``fill=None`` keeps the NaN.

Images (optional, read from the recorded session that metadata.json names, nearest frame in time):
``images=True`` adds ``rgb (W, 3, H, Wd)`` uint8; ``crop=S`` adds ``rgb_crop (W, 2, 3, S, S)`` uint8
and ``depth_crop (W, 2, S, S)`` float32 metres (0 = no depth or outside the image) centred on each
hand's 2D keypoints, with ``crop_valid (W, 2)``.

``window=None`` makes every session one item (variable length: use :func:`collate` to pad).
Every float tensor is float32 except times (float64); masks are bool.

Normalisation: :meth:`ProcessedSessionDataset.statistics` computes per-component mean / std /
min / max / count over the valid samples of all sessions; :meth:`save_statistics` writes them as
JSON beside the data (e.g. ``DATASET/normalisation.json``) and ``normalise=PATH_OR_DICT`` applies
``(x - mean) / std`` to ``position``, ``rpy`` and ``aperture`` (masked entries stay ``fill``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from handtraj.kernels.hand_model import HAND_NAMES
from handtraj.tensorpipe.session import FrameError, Session, SessionError

from .outputs import (
    METADATA_NAME, OutputError, frame_name, read_keypoints3d, read_metadata, read_trajectory_csv, trajectory_path,
)

ITEMS = ("frames", "trajectory")
#: the per-sample tensors that :meth:`statistics` covers and ``normalise`` applies to
NORMALISED = ("position", "rpy", "aperture")
STATISTICS_VERSION = 1


def _read_hands(folder: Path) -> dict[str, torch.Tensor]:
    hands = [read_trajectory_csv(trajectory_path(folder, hand)) for hand in HAND_NAMES]
    if hands[0].t.shape != hands[1].t.shape or not np.array_equal(hands[0].t, hands[1].t):
        raise OutputError(f"{folder}: the two trajectory CSVs are not on one clock")
    stack = lambda name: torch.from_numpy(np.stack([getattr(h, name) for h in hands], axis=1))  # noqa: E731
    aperture = stack("aperture")
    # the grasp state is known where the aperture is (a CSV without gripper columns: nowhere)
    grasp = torch.where(torch.isfinite(aperture), stack("grasp").double(), torch.nan)
    return {
        "t": torch.from_numpy(hands[0].t.copy()),
        "position": stack("position").float(),
        "quaternion": stack("quaternion").float(),
        "rpy": stack("rpy").float(),
        "valid": stack("valid"),
        "aperture": aperture.float(),
        "aperture_valid": torch.isfinite(aperture),
        "grasp": grasp.float(),
        "grasp_valid": torch.isfinite(grasp),
    }


def _nearest(stamps: np.ndarray, t: np.ndarray) -> np.ndarray:
    right = np.clip(np.searchsorted(stamps, t), 1, max(len(stamps) - 1, 1))
    left = right - 1
    return np.where(np.abs(stamps[left] - t) <= np.abs(stamps[right] - t), left, right).astype(np.int64)


class ProcessedSessionDataset(Dataset):
    """Windows over one or more processed sessions.

    Args:
        folders: OUT folders written by ``tensorpipe process``.
        items: ``"frames"`` or ``"trajectory"`` (see the module notes).
        window: items of this many consecutive frames / samples; None = whole sessions.
        stride: step between window starts (default ``window``: no overlap).
        require_valid: keep only windows where every sample of at least one hand is valid
            (``trajectory``) or the position keypoint of at least one hand is valid (``frames``).
        fill: the number missing entries get (masks say which); None keeps NaN.
        images: add the session's RGB frame for each step.
        crop: side in pixels of RGB and depth crops around each hand (None: no crops).
        normalise: statistics (a dict from :meth:`statistics` or a JSON file from
            :meth:`save_statistics`) to standardise ``position``, ``rpy``, ``aperture`` with.

    Items (``W`` = window length, hands ``(left, right)``):

    - ``frames``: ``t (W,)`` float64 s, ``uv (W, 2, 21, 3)`` pixels + confidence, ``keypoints
      (W, 2, 21, 3)`` metres camera frame, ``valid (W, 2, 21)``, ``raw_position (W, 2, 3)``,
      ``raw_rotation (W, 2, 3, 3)``, ``raw_valid (W, 2)``, ``session`` index.
    - ``trajectory``: ``t (W,)``, ``position (W, 2, 3)`` metres, ``quaternion (W, 2, 4)`` w first,
      ``rpy (W, 2, 3)`` rad, ``valid (W, 2)``, ``aperture (W, 2)`` metres and ``aperture_valid``,
      ``grasp (W, 2)`` 0/1 and ``grasp_valid``, ``session`` index; in the frame the folder's
      metadata names (``frames[i]`` of :attr:`frames`).
    """

    def __init__(
        self,
        folders: Iterable[str | Path],
        items: str = "trajectory",
        window: int | None = None,
        stride: int | None = None,
        require_valid: bool = False,
        fill: float | None = 0.0,
        images: bool = False,
        crop: int | None = None,
        normalise: Mapping[str, Any] | str | Path | None = None,
    ):
        if items not in ITEMS:
            raise ValueError(f"items must be one of {ITEMS}, got {items!r}")
        if window is not None and window < 1:
            raise ValueError(f"window must be >= 1 or None, got {window}")
        stride = stride or window
        if stride is not None and stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if crop is not None and crop < 1:
            raise ValueError(f"crop must be >= 1 pixel or None, got {crop}")
        self.folders = [Path(f) for f in folders]
        if not self.folders:
            raise ValueError("no processed session folders given")
        self.items, self.window, self.stride = items, window, stride
        self.fill, self.images, self.crop = fill, images, crop
        self.frames: list[str] = []
        self._data: list[dict[str, torch.Tensor]] = []
        self._sessions: list[Any] = []
        self._frame_uv: list[np.ndarray | None] = []
        for folder in self.folders:
            metadata = read_metadata(folder)
            if metadata.get("tool") != "tensorpipe process":
                raise OutputError(f"{folder}: not a `tensorpipe process` output")
            self.frames.append(frame_name(metadata, Path(folder) / METADATA_NAME))
            data = _read_hands(folder) if items == "trajectory" else self._load_frames(folder)
            self._data.append(data)
            if images or crop:
                self._attach_session(folder, metadata, data)
        self._index: list[tuple[int, int, int]] = []
        for number, data in enumerate(self._data):
            length = int(data["t"].shape[0])
            if window is None:
                spans = [(0, length)] if length else []
            else:
                spans = [(s, s + window) for s in range(0, length - window + 1, stride)]
            for start, stop in spans:
                if require_valid and not self._window_valid(data, start, stop):
                    continue
                self._index.append((number, start, stop))
        self.normalisation = None
        if normalise is not None:
            self.normalisation = load_statistics(normalise) if not isinstance(normalise, Mapping) else dict(normalise)

    @staticmethod
    def _load_frames(folder: Path) -> dict[str, torch.Tensor]:
        arrays = read_keypoints3d(folder / "keypoints3d.npz")
        keys = ("uv", "keypoints", "valid", "raw_position", "raw_rotation", "raw_valid")
        data = {"t": torch.from_numpy(arrays["t"].astype(np.float64)),
                "positions": torch.from_numpy(arrays["positions"].astype(np.int64))}
        for key in keys:
            value = torch.from_numpy(np.ascontiguousarray(arrays[key]))
            data[key] = value if value.dtype == torch.bool else value.float()
        return data

    def _attach_session(self, folder: Path, metadata: dict, data: dict[str, torch.Tensor]) -> None:
        """Per step the session position of its image and each hand's 2D centre (for crops)."""
        path = (metadata.get("session") or {}).get("path")
        if not path:
            raise OutputError(f"{folder}/metadata.json names no session; images and crops need it")
        try:
            session = Session.open(path)
        except SessionError as exc:
            raise OutputError(f"{folder}: the session for images cannot be read: {exc}") from None
        arrays = read_keypoints3d(folder / "keypoints3d.npz")
        uv = arrays["uv"][..., :2].astype(np.float64)  # (F, 2, 21, 2)
        seen = np.isfinite(uv).all(axis=-1) & (arrays["uv"][..., 2] > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            centre = np.where(seen[..., None], uv, 0).sum(axis=2) / seen.sum(axis=2)[..., None]  # (F, 2, 2)
        frame_positions = arrays["positions"].astype(np.int64)
        steps = _nearest(arrays["t"].astype(np.float64), data["t"].numpy())
        data["image_position"] = torch.from_numpy(frame_positions[steps])
        data["hand_centre"] = torch.from_numpy(centre[steps])
        self._sessions.append(session)

    def _window_valid(self, data: dict[str, torch.Tensor], start: int, stop: int) -> bool:
        if self.items == "trajectory":
            return bool(data["valid"][start:stop].all(dim=0).any())
        return bool(data["raw_valid"][start:stop].all(dim=0).any())

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        number, start, stop = self._index[i]
        data = self._data[number]
        item = {key: value[start:stop].clone() for key, value in data.items()
                if key not in ("image_position", "hand_centre", "positions")}
        if self.normalisation is not None:
            for key in NORMALISED:
                if key in item and key in self.normalisation:
                    stats = self.normalisation[key]
                    mean = torch.tensor(stats["mean"], dtype=item[key].dtype)
                    std = torch.tensor(stats["std"], dtype=item[key].dtype).clamp_min(1e-12)
                    item[key] = (item[key] - mean) / std
        if self.fill is not None:
            for key, value in item.items():
                if value.is_floating_point() and key != "t":
                    item[key] = torch.nan_to_num(value, nan=self.fill)
        if self.images or self.crop:
            item.update(self._pixels(number, data["image_position"][start:stop], data["hand_centre"][start:stop]))
        item["session"] = torch.tensor(number)
        return item

    def _pixels(self, number: int, positions: torch.Tensor, centres: torch.Tensor) -> dict[str, torch.Tensor]:
        session = self._sessions[number]
        camera = session.camera
        height, width = int(camera.height), int(camera.width)
        steps = positions.shape[0]
        out: dict[str, torch.Tensor] = {}
        rgb = np.zeros((steps, height, width, 3), np.uint8)
        for k, position in enumerate(positions.tolist()):
            try:
                rgb[k] = session.rgb(position)[:, :, ::-1]
            except FrameError:
                pass  # stays black; crop_valid says so below
        if self.images:
            out["rgb"] = torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous()
        if self.crop:
            size = self.crop
            centre = centres.numpy()
            ok = np.isfinite(centre).all(axis=-1)  # (W, 2)
            # the window convention of Session.depth_windows, so RGB and depth crops cover the same pixels
            corner = np.where(ok[..., None], np.rint(np.nan_to_num(centre)), 0).astype(np.int64) - size // 2
            crops = np.zeros((steps, 2, size, size, 3), np.uint8)
            padded = np.pad(rgb, ((0, 0), (size, size), (size, size), (0, 0)))
            for k in range(steps):
                for h in range(2):
                    if ok[k, h]:
                        col, row = corner[k, h] + size
                        crops[k, h] = padded[k, row:row + size, col:col + size]
            windows, frame_ok = session.depth_windows(positions.numpy(), np.where(ok[..., None], centre, np.nan), size)
            out["rgb_crop"] = torch.from_numpy(crops).permute(0, 1, 4, 2, 3).contiguous()
            out["depth_crop"] = windows.float()
            out["crop_valid"] = torch.from_numpy(ok) & frame_ok.bool()[:, None]
        return out

    def statistics(self) -> dict[str, Any]:
        """Per-component mean, std, min, max, count of ``position``, ``rpy``, ``aperture`` over valid samples.

        Returns:
            ``{"version", "items", "folders", "<name>": {"mean": [...], "std": [...], ...}}`` with one
            entry per component (``position``: x, y, z in metres, both hands pooled). A component never
            observed gets mean 0 and std 1 (so normalising leaves it unchanged) and count 0.
        """
        if self.items != "trajectory":
            raise ValueError("statistics are defined for items='trajectory'")
        result: dict[str, Any] = {"version": STATISTICS_VERSION, "items": self.items,
                                  "folders": [str(f) for f in self.folders]}
        for key in NORMALISED:
            mask_key = "aperture_valid" if key == "aperture" else "valid"
            values, counts = [], None
            for data in self._data:
                value = data[key].double()
                if value.dim() == 2:
                    value = value[..., None]
                mask = data[mask_key][..., None].expand_as(value) & torch.isfinite(value)
                values.append((value.reshape(-1, value.shape[-1]), mask.reshape(-1, value.shape[-1])))
            value = torch.cat([v for v, _ in values])
            mask = torch.cat([m for _, m in values])
            counts = mask.sum(dim=0)
            safe = torch.where(mask, value, torch.zeros_like(value))
            mean = safe.sum(dim=0) / counts.clamp_min(1)
            var = (torch.where(mask, value - mean, torch.zeros_like(value)) ** 2).sum(dim=0) / counts.clamp_min(1)
            big = torch.tensor(math.inf, dtype=value.dtype)
            minimum = torch.where(mask, value, big).min(dim=0).values
            maximum = torch.where(mask, value, -big).max(dim=0).values
            seen = counts > 0
            result[key] = {
                "mean": torch.where(seen, mean, 0.0).tolist(),
                "std": torch.where(seen & (var > 0), var.sqrt(), 1.0).tolist(),
                "min": torch.where(seen, minimum, 0.0).tolist(),
                "max": torch.where(seen, maximum, 0.0).tolist(),
                "count": counts.tolist(),
            }
        return result

    def save_statistics(self, path: str | Path) -> Path:
        """Write :meth:`statistics` as JSON (keep it beside the data it describes)."""
        path = Path(path)
        path.write_text(json.dumps(self.statistics(), indent=2) + "\n", encoding="utf-8")
        return path


def load_statistics(path: str | Path) -> dict[str, Any]:
    """Read a statistics file written by :meth:`ProcessedSessionDataset.save_statistics`."""
    path = Path(path)
    try:
        statistics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise OutputError(f"{path}: not a readable statistics file ({exc})") from None
    if statistics.get("version") != STATISTICS_VERSION:
        raise OutputError(f"{path}: statistics version {statistics.get('version')!r}, expected {STATISTICS_VERSION}")
    return statistics


def collate(items: Sequence[Mapping[str, torch.Tensor]], pad_value: float = 0.0) -> dict[str, torch.Tensor]:
    """Batch items of different lengths (``window=None`` or the last window of a session).

    Every tensor with a leading time axis is padded at the end to the longest item's length with
    ``pad_value`` (masks with False) and stacked to ``(B, T, ...)``; ``session`` and other
    scalars are stacked to ``(B,)``. Added: ``length (B,)`` int64 and ``pad_mask (B, T)`` bool,
    True on real steps and False on padding: multiply a loss by it (and by the items' own masks).

    Use: ``DataLoader(dataset, batch_size=8, collate_fn=collate)``.
    """
    if not items:
        raise ValueError("collate needs at least one item")
    lengths = torch.tensor([int(item["t"].shape[0]) for item in items], dtype=torch.int64)
    longest = int(lengths.max())
    batch: dict[str, torch.Tensor] = {}
    for key in items[0]:
        values = [item[key] for item in items]
        if values[0].dim() == 0:
            batch[key] = torch.stack(values)
            continue
        padded = []
        for value in values:
            missing = longest - value.shape[0]
            if missing:
                fill = False if value.dtype == torch.bool else pad_value
                value = torch.cat([value, value.new_full((missing, *value.shape[1:]), fill)])
            padded.append(value)
        batch[key] = torch.stack(padded)
    batch["length"] = lengths
    batch["pad_mask"] = torch.arange(longest)[None, :] < lengths[:, None]
    return batch
