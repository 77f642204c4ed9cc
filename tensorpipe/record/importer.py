"""Import a thesis-era recording: a folder tree of numbered ``.jpg`` + ``.npy`` pairs, no manifest.

The thesis stored registered RGB as JPG and depth as ``.npy`` in sub-folders of at most 500 frames,
with no timestamps and the camera parameters in the code. The importer pairs files in the same folder by
the last number in their names (``123.jpg`` with ``123.npy``, ``rgb_000123.jpg`` with
``depth_000123.npy``), orders them by folder (natural order) and number, and writes a session whose timestamps are **synthetic**: frame
position / nominal rate (the thesis recorded none; its effective rate was about half the nominal
one, so these times are only as good as that assumption; the manifest says so in
``extra.timestamps``). The source tree is never modified: files are hard-linked when possible
(same file system) and copied otherwise; depth stored as float millimetres is converted to
float32 metres (a new file, since our format allows only uint16 mm or float32 m).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handtraj.kernels.intrinsics import PinholeCamera
from handtraj.tensorpipe.calibration import read_opencv_calibration
from handtraj.tensorpipe.config import bundled_config, read_yaml
from handtraj.tensorpipe.session import (
    MANIFEST_NAME, SessionError, SessionWriter, _tmp_name, encode_npy,
)

log = logging.getLogger(__name__)

_NUMBER = re.compile(r"(\d+)(?!.*\d)")


@dataclass
class ImportResult:
    session: Path
    frames: int
    linked: int
    copied: int
    converted: int
    depth_unit: str
    source_depth: str
    camera_source: str
    unpaired: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def camera_from_file(path: str | Path, width: int = 512, height: int = 424) -> PinholeCamera:
    """Intrinsics from an OpenCV calibration YAML (iai_kinect2 ``calib_ir.yaml``) or a YAML with a
    ``camera:`` mapping (``configs/kinect2.yaml``). The registered frame is undistorted, so the
    distortion is set to zero in both cases."""
    path = Path(path)
    text = path.read_text(encoding="utf-8", errors="replace") if path.is_file() else ""
    if not path.is_file():
        raise FileNotFoundError(f"camera calibration {path} does not exist")
    if "cameraMatrix" in text:
        return read_opencv_calibration(path, width=width, height=height, use_distortion=False)
    data = read_yaml(path)
    if "camera" not in data:
        raise ValueError(f"{path}: neither an OpenCV calibration (cameraMatrix) nor a YAML with a 'camera' mapping")
    camera = PinholeCamera.from_dict(data["camera"])
    return PinholeCamera(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)


def default_camera() -> PinholeCamera:
    return PinholeCamera.from_dict(bundled_config("kinect2.yaml")["camera"])


def _natural(text: str) -> tuple:
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text))


def find_pairs(source: Path) -> tuple[list[tuple[int, Path, Path]], list[str]]:
    """``(number, jpg, npy)`` in recording order, and the files that have no partner (in words).

    Files pair up within their folder by number; folders go in natural order (``2`` before
    ``10``), so trees numbered through (``000/0..499``, ``001/500..999``) and trees that restart
    numbering in every folder both come out in order.
    """
    jpgs: dict[tuple, Path] = {}
    npys: dict[tuple, Path] = {}
    problems: list[str] = []
    for path in sorted(source.rglob("*")):
        suffix = path.suffix.lower()
        if suffix not in (".jpg", ".jpeg", ".npy") or not path.is_file() or path.name.startswith("."):
            continue
        match = _NUMBER.search(path.stem)
        if match is None:
            problems.append(f"{path}: no frame number in the name, ignored")
            continue
        key = (_natural(str(path.parent.relative_to(source))), int(match.group(1)))
        target = npys if suffix == ".npy" else jpgs
        if key in target:
            problems.append(f"{path}: frame number {key[1]} already taken by {target[key]}, ignored")
            continue
        target[key] = path
    pairs = [(key[1], jpgs[key], npys[key]) for key in sorted(set(jpgs) & set(npys))]
    problems += [f"{jpgs[k]}: no depth .npy for frame {k[1]}" for k in sorted(set(jpgs) - set(npys))]
    problems += [f"{npys[k]}: no .jpg for frame {k[1]}" for k in sorted(set(npys) - set(jpgs))]
    return pairs, problems


def _depth_kind(path: Path, source_unit: str) -> str:
    """How the source stores depth: 'uint16_mm', 'float_m' or 'float_mm'."""
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise SessionError(f"{path}: not a readable .npy file ({exc})") from None
    if array.dtype == np.uint16:
        return "uint16_mm"
    if array.dtype.kind != "f":
        raise SessionError(f"{path}: depth of dtype {array.dtype}; expected uint16 millimetres or float metres/millimetres")
    if source_unit in ("m", "mm"):
        return f"float_{source_unit}"
    values = np.asarray(array, dtype=np.float64)
    valid = values[np.isfinite(values) & (values > 0)]
    # Kinect depth is 0.5..4.5 m: a median above 20 can only be millimetres.
    return "float_mm" if valid.size and float(np.median(valid)) > 20 else "float_m"


def _place(src: Path, dst: Path, link: bool) -> bool:
    """``src`` at ``dst`` (hard link, else copy) through a temporary name; True if linked."""
    tmp = _tmp_name(dst)
    if tmp.exists():
        tmp.unlink()
    linked = False
    if link:
        try:
            os.link(src, tmp)
            linked = True
        except OSError:
            linked = False
    if not linked:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    return linked


def import_folder(
    source: str | Path,
    destination: str | Path,
    *,
    camera: PinholeCamera | None = None,
    camera_source: str = "",
    rate_hz: float = 30.0,
    link: bool = True,
    source_depth_unit: str = "auto",
    frames_per_folder: int = 500,
) -> ImportResult:
    """Turn a thesis-era folder tree into a session at ``destination`` (which must not exist).

    Args:
        source: folder tree of numbered ``.jpg`` + ``.npy`` pairs.
        camera: intrinsics of the registered frame; ``configs/kinect2.yaml`` (thesis values) if None.
        rate_hz: nominal rate the synthetic timestamps assume.
        link: hard-link files where possible (else copy); the source is never changed.
        source_depth_unit: ``"auto"`` (uint16 = mm; float: median > 20 = mm), ``"mm"`` or ``"m"``.
    """
    import cv2

    source = Path(source)
    if not source.is_dir():
        raise SessionError(f"{source} is not a folder")
    if (source / MANIFEST_NAME).exists():
        raise SessionError(f"{source} is already a session (it has {MANIFEST_NAME}); nothing to import")
    if camera is None:
        camera, camera_source = default_camera(), "configs/kinect2.yaml (thesis intrinsics: fallback)"
    pairs, problems = find_pairs(source)
    if not pairs:
        raise SessionError(f"{source}: no numbered .jpg + .npy pairs found")
    first_jpg = cv2.imread(str(pairs[0][1]), cv2.IMREAD_COLOR)
    if first_jpg is None:
        raise SessionError(f"{pairs[0][1]}: not a decodable JPG")
    if first_jpg.shape[:2] != (camera.height, camera.width):
        raise SessionError(f"{pairs[0][1]}: image is {first_jpg.shape[1]}x{first_jpg.shape[0]}, the camera "
                           f"({camera_source or 'given'}) is {camera.width}x{camera.height}")
    kind = _depth_kind(pairs[0][2], source_depth_unit)
    depth_unit = "uint16_mm" if kind == "uint16_mm" else "float32_m"
    extra = {
        "imported_from": str(source.resolve()),
        "timestamps": f"synthetic: position / {rate_hz:g} Hz (the source recorded no timestamps)",
        "camera_source": camera_source,
        "source_depth": kind,
        "source_numbers": "source_map.csv (index -> source files)",
    }
    result = ImportResult(session=Path(destination), frames=0, linked=0, copied=0, converted=0,
                          depth_unit=depth_unit, source_depth=kind, camera_source=camera_source,
                          unpaired=problems)
    writer = SessionWriter(destination, camera, nominal_rate_hz=rate_hz, depth_unit=depth_unit,
                           device={"model": "unknown (imported thesis-era recording)", "serial": None},
                           frames_per_folder=frames_per_folder, extra=extra)
    source_map = open(writer.path / "source_map.csv", "w", encoding="utf-8", newline="")
    source_map.write("index,source_number,source_rgb,source_depth\n")
    clean = False
    try:
        for number, jpg, npy in pairs:
            try:
                depth = np.load(npy, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                result.skipped.append(f"{npy}: unreadable .npy ({exc}), frame {number} skipped")
                continue
            if depth.shape != (camera.height, camera.width):
                result.skipped.append(f"{npy}: depth {depth.shape} is not the camera's {camera.height}x{camera.width}, frame {number} skipped")
                continue
            index = writer.reserve_index()
            names = writer.relative_paths(index)
            writer.ensure_folder(index)
            rgb_dst, depth_dst = writer.path / names["rgb"], writer.path / names["depth"]
            linked = _place(jpg, rgb_dst, link)
            if kind in ("uint16_mm", "float_m") and depth.dtype in (np.uint16, np.float32):
                linked &= _place(npy, depth_dst, link)
            else:
                scale = 0.001 if kind == "float_mm" else 1.0
                metres = np.asarray(depth, dtype=np.float64) * scale
                metres = np.where(np.isfinite(metres) & (metres > 0), metres, 0).astype(np.float32)
                tmp = _tmp_name(depth_dst)
                tmp.write_bytes(encode_npy(metres))
                os.replace(tmp, depth_dst)
                result.converted += 1
            result.linked += int(linked)
            result.copied += int(not linked)
            writer.append_row(index, index / rate_hz, names)
            source_map.write(f"{index},{number},{jpg},{npy}\n")
            result.frames += 1
        clean = True
    finally:
        source_map.close()
        writer.manifest["extra"]["skipped"] = len(result.skipped)
        writer.manifest["extra"]["unpaired"] = len(problems)
        writer.close(clean=clean, counters={"offered": len(pairs), "written": result.frames,
                                            "dropped": len(pairs) - result.frames})
    for message in problems + result.skipped:
        log.warning("%s", message)
    return result
