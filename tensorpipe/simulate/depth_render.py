"""Depth rendering by ray-casting capsules, plus a splatted leather sheet, and the ToF sensor model.

The sensor sees skin, not joint centres: every bone is a capsule of its real radius, the palm is
filled with bars, the forearm and upper arm continue behind the wrist, the person's torso and
head stand behind the hands, and a wall and floor close the scene. The leather is a dense grid of
surface points splatted into the same z-buffer.

All z-buffering is one ``scatter_reduce(amin)`` over int64 keys that pack the depth (micrometres)
with the label of the surface, so the depth and *what* was seen at every pixel come out together.
Only the pixels inside each capsule's projected bounding box are tested (capsules are looped over,
frames and pixels are batched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from handtraj.kernels.camera import PinholeCamera, pixel_rays, project
from handtraj.kernels.hand_model import NUM_KEYPOINTS, PARENT

from .config import DepthSimConfig, SimulationConfig
from .kinematics import bone_radii, incident_bones
from .motions import SceneState

# ---------------------------------------------------------------------------- labels
LABEL_NONE = 0
LABELS_PER_HAND = 32
KNUCKLE_BAR, PALM_BAR_DISTAL, PALM_BAR_PROXIMAL, FOREARM, UPPER_ARM = 21, 22, 23, 24, 25
LEATHER, TORSO, HEAD, WALL, FLOOR = 70, 71, 72, 73, 74
_LABEL_SHIFT = 7
_LABEL_BITS = 1 << _LABEL_SHIFT  # labels < 128 share an int64 with the depth in micrometres
_NO_HIT = torch.iinfo(torch.int64).max


def hand_label(hand: int, part: int) -> int:
    """Label of a hand part: a bone by its child keypoint (1..20) or one of the bar constants."""
    return 1 + LABELS_PER_HAND * hand + part


def own_labels(hand: int, joint: int) -> tuple[int, ...]:
    """Surfaces that count as the joint's own skin (its bones, and the palm / forearm at the wrist)."""
    parts = list(incident_bones(joint))
    if joint == 0:
        parts += [PALM_BAR_PROXIMAL, FOREARM]
    if joint in (5, 9, 13, 17):
        parts += [KNUCKLE_BAR]
    return tuple(hand_label(hand, p) for p in parts)


def occluder_kind(label: torch.Tensor, hand: int, joint: int) -> torch.Tensor:
    """0 own skin, 1 same hand, 2 other hand, 3 leather, 4 body/arm, 5 background/none."""
    own = torch.zeros_like(label, dtype=torch.bool)
    for lab in own_labels(hand, joint):
        own |= label == lab
    start = hand_label(hand, 0)
    same = (label >= start) & (label < start + LABELS_PER_HAND) & ~own
    same_arm = (label == hand_label(hand, FOREARM)) | (label == hand_label(hand, UPPER_ARM))
    other_start = hand_label(1 - hand, 0)
    other = (label >= other_start) & (label < other_start + LABELS_PER_HAND)
    other_arm = (label == hand_label(1 - hand, FOREARM)) | (label == hand_label(1 - hand, UPPER_ARM))
    kind = torch.full_like(label, 5, dtype=torch.int8)
    kind[(label == TORSO) | (label == HEAD) | (same_arm & ~own) | other_arm] = 4
    kind[label == LEATHER] = 3
    kind[other & ~other_arm] = 2
    kind[same & ~same_arm] = 1
    kind[own] = 0
    return kind


def is_skin(label: torch.Tensor) -> torch.Tensor:
    """Hands and forearms (bare skin; the upper arm is covered by a sleeve)."""
    hand_part = (label >= 1) & (label < 1 + 2 * LABELS_PER_HAND)
    part = (label - 1) % LABELS_PER_HAND
    return hand_part & (part != UPPER_ARM)


# ---------------------------------------------------------------------------- geometry
def ray_capsule(rays: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius: float) -> torch.Tensor:
    """Nearest intersection of rays from the camera centre with one capsule per batch entry.

    Everything that does not depend on the ray is computed once per capsule, so a pixel costs
    two dot products and a handful of scalar operations.

    Args:
        rays: ``(*, P, 3)`` unit directions (camera frame).
        a, b: ``(*, 3)`` segment end points, metres; ``a == b`` is a sphere.
        radius: metres.

    Returns:
        ``(*, P)`` ray parameter ``t`` (metres along the unit ray), ``inf`` where the ray misses.
    """
    ba = (b - a).unsqueeze(-2)  # (*, 1, 3)
    oa = (-a).unsqueeze(-2)
    baba = (ba * ba).sum(-1)  # (*, 1)
    baoa = (ba * oa).sum(-1)
    oaoa = (oa * oa).sum(-1)
    obob = (b * b).sum(-1, keepdim=True)
    r2 = radius * radius
    bard = (rays * ba).sum(-1)  # (*, P)
    rdoa = (rays * oa).sum(-1)
    qa = baba - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - r2 * baba
    h = qb * qb - qa * qc
    cylinder = baba > 1e-14
    safe_qa = torch.where(qa > 1e-14, qa, torch.ones_like(qa))
    t_body = (-qb - torch.sqrt(h.clamp_min(0))) / safe_qa
    y = baoa + t_body * bard
    body_hit = cylinder & (qa > 1e-14) & (h >= 0) & (y > 0) & (y < baba)
    # end spheres: the one on the side the body hit fell off (or the only one of a sphere)
    use_a = ~cylinder | (y <= 0)
    cb = torch.where(use_a, rdoa, rdoa - bard)
    cc = torch.where(use_a, oaoa, obob) - r2
    h2 = cb * cb - cc
    t_cap = -cb - torch.sqrt(h2.clamp_min(0))
    cap_hit = (h2 >= 0) & (~cylinder | (h >= 0))
    inf = torch.full_like(t_body, float("inf"))
    t = torch.where(body_hit, t_body, torch.where(cap_hit, t_cap, inf))
    return torch.where(t > 0, t, inf)


def capsule_normal(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(*, 3)`` unit outward normals of capsule surface ``points`` (``a``, ``b`` broadcast)."""
    ba = b - a
    along = (((points - a) * ba).sum(-1) / (ba * ba).sum(-1).clamp_min(1e-30)).clamp(0, 1)
    normal = points - (a + ba * along.unsqueeze(-1))
    return normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)


@dataclass
class Capsules:
    """``a``, ``b``: ``(T, C, 3)`` metres; ``radius``: ``(C,)``; ``label``: ``(C,)`` int."""

    a: torch.Tensor
    b: torch.Tensor
    radius: torch.Tensor
    label: torch.Tensor


def hand_capsules(state: SceneState, radii_bones: np.ndarray, sim_hand, dtype=torch.float32) -> Capsules:
    """Both hands (those ``state.present``), forearms and upper arms as capsules."""
    kp = state.keypoints
    a_list, b_list, r_list, l_list = [], [], [], []
    for hand in (0, 1):
        if not state.present[hand]:
            continue
        k = kp[:, hand]
        for j in range(1, NUM_KEYPOINTS):
            a_list.append(k[:, PARENT[j]]), b_list.append(k[:, j]), r_list.append(radii_bones[j]), l_list.append(hand_label(hand, j))
        bars = ((KNUCKLE_BAR, 1.0), (PALM_BAR_DISTAL, 0.62), (PALM_BAR_PROXIMAL, 0.28))
        for part, fraction in bars:
            a_list.append(k[:, 0] + fraction * (k[:, 5] - k[:, 0]))
            b_list.append(k[:, 0] + fraction * (k[:, 17] - k[:, 0]))
            r_list.append(sim_hand.radius_carpal_m if part == PALM_BAR_PROXIMAL else sim_hand.radius_metacarpal_m)
            l_list.append(hand_label(hand, part))
        a_list.append(k[:, 0]), b_list.append(state.elbow[:, hand]), r_list.append(sim_hand.radius_forearm_m), l_list.append(hand_label(hand, FOREARM))
        a_list.append(state.elbow[:, hand]), b_list.append(state.shoulder[:, hand]), r_list.append(sim_hand.radius_upper_arm_m), l_list.append(hand_label(hand, UPPER_ARM))
    return Capsules(
        a=torch.as_tensor(np.stack(a_list, 1), dtype=dtype), b=torch.as_tensor(np.stack(b_list, 1), dtype=dtype),
        radius=torch.as_tensor(r_list, dtype=dtype), label=torch.as_tensor(l_list, dtype=torch.int64),
    )


@dataclass
class RenderResult:
    """Noise-free render of ``T`` frames.

    Attributes:
        depth: ``(T, H, W)`` float32 z in metres; 0 where nothing was hit.
        label: ``(T, H, W)`` int16 surface label (module constants).
        cos_incidence: ``(T, H, W)`` cosine between the surface normal and the viewing ray.
        region: ``(v0, v1, u0, u1)`` rows/columns holding everything that moves; outside it the
            frames are the static scene.
    """

    depth: torch.Tensor
    label: torch.Tensor
    cos_incidence: torch.Tensor
    region: tuple[int, int, int, int] | None = None


class SceneRenderer:
    """Ray-casts the registered 512x424 depth frame of a :class:`SceneState`."""

    def __init__(self, camera: PinholeCamera, config: SimulationConfig, chunk_frames: int = 24):
        self.camera = camera
        self.config = config
        self.chunk = chunk_frames
        H, W = camera.height, camera.width
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        rays = pixel_rays(torch.stack((u, v), -1), camera)  # (H, W, 3), z = 1
        # float32 is exact enough (capsules are tested relative to their own end point: ~0.1 mm)
        self.ray_z = (1.0 / rays.norm(dim=-1)).reshape(-1).float()  # depth per unit ray length
        self.rays = (rays / rays.norm(dim=-1, keepdim=True)).reshape(-1, 3).float()
        self.radii_bones = bone_radii(config.hand)
        self.static_key, self.static_cos = self._render_static()
        hit = self.static_key != _NO_HIT
        self.static_depth = torch.where(hit, (self.static_key >> _LABEL_SHIFT).float() * 1e-6, torch.zeros(H * W)).reshape(H, W)
        self.static_label = torch.where(hit, self.static_key & (_LABEL_BITS - 1), torch.zeros_like(self.static_key)).to(torch.int16).reshape(H, W)

    # ------------------------------------------------------------------ static scene
    def _render_static(self) -> tuple[torch.Tensor, torch.Tensor]:
        scene = self.config.scene
        rays = self.rays
        key = torch.full((rays.shape[0],), _NO_HIT, dtype=torch.int64)
        cos = torch.zeros(rays.shape[0], dtype=torch.float32)
        chest_z = scene.distance_m + scene.body_behind_grasp_m + 0.13
        x0, y0 = scene.lateral_offset_m, scene.height_m
        bodies = [
            (torch.tensor([x0 - 0.07, y0 - 0.22, chest_z]), torch.tensor([x0 - 0.07, y0 + 0.45, chest_z]), 0.13, TORSO),
            (torch.tensor([x0 + 0.07, y0 - 0.22, chest_z]), torch.tensor([x0 + 0.07, y0 + 0.45, chest_z]), 0.13, TORSO),
            (torch.tensor([x0, y0 - 0.52, chest_z]), torch.tensor([x0, y0 - 0.52, chest_z]), 0.10, HEAD),
        ]
        for a, b, radius, label in bodies:
            a, b = a.float(), b.float()
            t = ray_capsule(rays, a, b, radius)
            hit_t = torch.where(torch.isfinite(t), t, torch.zeros_like(t)).unsqueeze(-1)
            normal = capsule_normal(rays * hit_t, a, b)
            key, cos = self._merge(key, cos, torch.arange(rays.shape[0]), t * self.ray_z, normal, rays, label)
        # wall (fronto-parallel) and floor (1.1 m below the optical axis, y down)
        wall_t = scene.wall_distance_m / self.rays[:, 2]
        wall_n = torch.tensor([0.0, 0.0, -1.0]).expand_as(rays)
        key, cos = self._merge(key, cos, torch.arange(rays.shape[0]), wall_t * self.ray_z, wall_n, rays, WALL)
        floor_y = 1.1 + scene.height_m
        floor_t = torch.where(rays[:, 1] > 1e-6, floor_y / rays[:, 1].clamp_min(1e-6), torch.full_like(wall_t, float("inf")))
        floor_n = torch.tensor([0.0, -1.0, 0.0]).expand_as(rays)
        key, cos = self._merge(key, cos, torch.arange(rays.shape[0]), floor_t * self.ray_z, floor_n, rays, FLOOR)
        return key, cos

    @staticmethod
    def _keys(depth: torch.Tensor, label) -> torch.Tensor:
        finite = torch.isfinite(depth) & (depth > 0)
        micrometres = torch.round(torch.where(finite, depth, torch.zeros_like(depth)) * 1e6).to(torch.int64)
        key = (micrometres << _LABEL_SHIFT) + torch.as_tensor(label, dtype=torch.int64)
        return torch.where(finite, key, torch.full_like(key, _NO_HIT))

    def _merge(self, key, cos, index, depth, normal, rays, label):
        candidate = self._keys(depth, label)
        better = candidate < key[index]
        key = key.clone()
        cos = cos.clone()
        key[index[better]] = candidate[better]
        cos[index[better]] = (-(normal * rays).sum(-1)).clamp(0, 1)[better]
        return key, cos

    # ------------------------------------------------------------------ frames
    def chunks(self, state: SceneState):
        """Yield ``(start, stop, RenderResult)`` chunk by chunk (bounded memory)."""
        T = state.keypoints.shape[0]
        capsules = hand_capsules(state, self.radii_bones, self.config.hand)
        has_sheet = state.sheet is not None
        sheet = torch.as_tensor(state.sheet, dtype=torch.float32) if has_sheet else None
        sheet_normal = torch.as_tensor(state.sheet_normal, dtype=torch.float32) if has_sheet else None
        for start in range(0, T, self.chunk):
            stop = min(T, start + self.chunk)
            chunk_caps = Capsules(capsules.a[start:stop], capsules.b[start:stop], capsules.radius, capsules.label)
            d, l, c, region = self._render_chunk(chunk_caps, sheet[start:stop] if has_sheet else None,
                                                 sheet_normal[start:stop] if has_sheet else None)
            yield start, stop, RenderResult(depth=d, label=l, cos_incidence=c, region=region)

    def render(self, state: SceneState) -> RenderResult:
        """Noise-free depth, labels and incidence of every frame of ``state`` (small ``T`` only)."""
        parts = [result for _, _, result in self.chunks(state)]
        regions = [p.region for p in parts]
        region = (min(r[0] for r in regions), max(r[1] for r in regions), min(r[2] for r in regions), max(r[3] for r in regions))
        return RenderResult(depth=torch.cat([p.depth for p in parts]), label=torch.cat([p.label for p in parts]),
                            cos_incidence=torch.cat([p.cos_incidence for p in parts]), region=region)

    def static_result(self) -> RenderResult:
        """The static scene alone as a one-frame render."""
        H, W = self.camera.height, self.camera.width
        return RenderResult(depth=self.static_depth[None], label=self.static_label[None],
                            cos_incidence=self.static_cos.reshape(1, H, W), region=None)

    def _render_chunk(self, caps: Capsules, sheet: torch.Tensor | None, sheet_normal: torch.Tensor | None):
        Tc = caps.a.shape[0]
        H, W = self.camera.height, self.camera.width
        HW = H * W
        frame_base = torch.arange(Tc).unsqueeze(-1) * HW
        keys, index, coss = [], [], []
        fx = self.camera.fx
        for c in range(caps.a.shape[1]):
            a, b, radius = caps.a[:, c], caps.b[:, c], float(caps.radius[c])
            uv = project(torch.stack((a, b), 1), self.camera)  # (Tc, 2, 2)
            z_near = (torch.minimum(a[:, 2], b[:, 2]) - radius).clamp_min(0.05)
            pad = radius * fx / z_near + 2.0
            lo = (uv.amin(1) - pad[:, None]).floor().clamp_min(0)
            hi = (uv.amax(1) + pad[:, None]).ceil()
            hi = torch.minimum(hi, torch.tensor([W - 1.0, H - 1.0], dtype=hi.dtype))
            size = (hi - lo + 1).clamp_min(0)
            box_w, box_h = int(size[:, 0].max()), int(size[:, 1].max())
            if box_w <= 0 or box_h <= 0:
                continue
            du = torch.arange(box_w)
            dv = torch.arange(box_h)
            u = lo[:, 0].long()[:, None, None] + du[None, None, :]
            v = lo[:, 1].long()[:, None, None] + dv[None, :, None]
            inside = (u <= hi[:, 0].long()[:, None, None]) & (v <= hi[:, 1].long()[:, None, None])
            pixel = (v * W + u).clamp(0, HW - 1).reshape(Tc, -1)  # (Tc, bh * bw)
            rays = self.rays[pixel]
            t = ray_capsule(rays, a, b, radius)
            hit = torch.isfinite(t) & inside.reshape(Tc, -1)
            if not bool(hit.any()):
                continue
            frame = torch.arange(Tc).unsqueeze(-1).expand_as(pixel)[hit]
            ray_hit = rays[hit]
            t_hit = t[hit]
            normal = capsule_normal(ray_hit * t_hit.unsqueeze(-1), a[frame], b[frame])
            index.append(torch.stack((frame, pixel[hit]), 0))
            keys.append(self._keys(t_hit * self.ray_z[pixel[hit]], caps.label[c]))
            coss.append((-(normal * ray_hit).sum(-1)).clamp(0, 1))
        if sheet is not None:
            k, i, cs = self._splat_sheet(sheet, sheet_normal, frame_base)
            keys.append(k), index.append(i), coss.append(cs)
        if not keys:  # nothing that moves is in view: the static scene
            H, W = self.camera.height, self.camera.width
            return (self.static_depth.expand(Tc, H, W).clone(), self.static_label.expand(Tc, H, W).clone(),
                    self.static_cos.reshape(H, W).expand(Tc, H, W).clone(), (0, 1, 0, 1))
        keys_all = torch.cat(keys)
        frame_pixel = torch.cat(index, 1)
        cos_all = torch.cat(coss)
        # z-buffer only over the region the moving things cover; the static scene everywhere else
        v_all, u_all = frame_pixel[1] // W, frame_pixel[1] % W
        v0, v1 = max(int(v_all.min()) - 2, 0), min(int(v_all.max()) + 3, H)
        u0, u1 = max(int(u_all.min()) - 2, 0), min(int(u_all.max()) + 3, W)
        ch, cw = v1 - v0, u1 - u0
        crop_index = frame_pixel[0] * (ch * cw) + (v_all - v0) * cw + (u_all - u0)
        static_key = self.static_key.reshape(H, W)[v0:v1, u0:u1].reshape(-1)
        best = static_key.repeat(Tc).scatter_reduce_(0, crop_index, keys_all, reduce="amin", include_self=True)
        winner = keys_all == best[crop_index]
        cos_crop = self.static_cos.reshape(H, W)[v0:v1, u0:u1].reshape(-1).repeat(Tc)
        cos_crop[crop_index[winner]] = cos_all[winner]
        hit = best != _NO_HIT
        depth_crop = torch.where(hit, (best >> _LABEL_SHIFT).float() * 1e-6, torch.zeros_like(cos_crop))
        label_crop = torch.where(hit, best & (_LABEL_BITS - 1), torch.zeros_like(best)).to(torch.int16)
        depth = self.static_depth.expand(Tc, H, W).clone()
        label = self.static_label.expand(Tc, H, W).clone()
        cos = self.static_cos.reshape(H, W).expand(Tc, H, W).clone()
        depth[:, v0:v1, u0:u1] = depth_crop.reshape(Tc, ch, cw)
        label[:, v0:v1, u0:u1] = label_crop.reshape(Tc, ch, cw)
        cos[:, v0:v1, u0:u1] = cos_crop.reshape(Tc, ch, cw)
        return depth, label, cos, (v0, v1, u0, u1)

    def _splat_sheet(self, sheet: torch.Tensor, sheet_normal: torch.Tensor, frame_base: torch.Tensor):
        """Leather surface points, dense enough for < 1 px spacing, into the z-buffer."""
        Tc = sheet.shape[0]
        H, W = self.camera.height, self.camera.width
        leather = self.config.leather
        z_near = float(sheet[..., 2].min().clamp_min(0.3))
        cols = int(np.ceil(leather.width_m * self.camera.fx / z_near * 1.4)) + 2
        rows = int(np.ceil(leather.height_m * self.camera.fy / z_near * 1.4)) + 2
        grid = F.interpolate(sheet.permute(0, 3, 1, 2), size=(rows, cols), mode="bilinear", align_corners=True)
        normal = F.interpolate(sheet_normal.permute(0, 3, 1, 2), size=(rows, cols), mode="bilinear", align_corners=True)
        points = grid.permute(0, 2, 3, 1).reshape(Tc, -1, 3)
        normal = normal.permute(0, 2, 3, 1).reshape(Tc, -1, 3)
        uv = torch.round(project(points, self.camera))
        u, v = uv[..., 0], uv[..., 1]
        ok = (points[..., 2] > 0.05) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        pixel = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()
        rays = self.rays[pixel]
        # the depth seen through the pixel centre: the plane of the surface sample along that ray
        n = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        denominator = (n * rays).sum(-1)
        t_plane = (n * points).sum(-1) / torch.where(denominator.abs() > 1e-3, denominator, torch.full_like(denominator, 1e-3))
        t_point = points.norm(dim=-1)
        t = torch.where((t_plane - t_point).abs() < 0.01, t_plane, t_point)
        depth = t * self.ray_z[pixel]
        keys = self._keys(depth[ok], LEATHER)
        index = torch.stack((torch.arange(Tc).unsqueeze(-1).expand_as(pixel)[ok], pixel[ok]), 0)
        cos = (n * rays).sum(-1).abs()[ok]
        return keys, index, cos


# ---------------------------------------------------------------------------- sensor
def _neighbourhood(depth: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest and farthest valid depth in each pixel's 3x3 neighbourhood (``(T, H, W)``)."""
    big = torch.full_like(depth, 1e3)
    near = torch.where(valid, depth, big)
    far = torch.where(valid, depth, torch.zeros_like(depth))
    for dim in (1, 2):
        n = near.size(dim)
        near = torch.minimum(torch.minimum(near, torch.cat((near.narrow(dim, 1, n - 1), near.narrow(dim, n - 1, 1)), dim)),
                             torch.cat((near.narrow(dim, 0, 1), near.narrow(dim, 0, n - 1)), dim))
        far = torch.maximum(torch.maximum(far, torch.cat((far.narrow(dim, 1, n - 1), far.narrow(dim, n - 1, 1)), dim)),
                            torch.cat((far.narrow(dim, 0, 1), far.narrow(dim, 0, n - 1)), dim))
    return near, far


def sensor_depth(render: RenderResult, config: DepthSimConfig, generator: torch.Generator,
                 background: torch.Tensor | None = None) -> torch.Tensor:
    """What a Kinect v2 would return for a noise-free render (float32 metres, 0 = invalid).

    Noise grows with the square of the distance and at grazing angles; skin reads slightly too
    far; pixels at depth edges mix foreground and background ("flying pixels") or drop out;
    random pixels drop out; everything outside the sensor's range is invalid.

    Args:
        render: ``(T, H, W)`` noise-free depth, labels and incidence.
        background: optional ``(K, H, W)`` sensor frames of the static scene alone; with it only
            ``render.region`` is simulated per frame and the rest comes from a randomly chosen
            background frame (the far scene is never sampled by the pipeline; this saves most of
            the time).

    Returns:
        ``(T, H, W)`` float32 metres.
    """
    if background is not None and render.region is not None:
        v0, v1, u0, u1 = render.region
        pick = torch.randint(background.shape[0], (render.depth.shape[0],), generator=generator)
        out = background[pick].clone()
        crop = RenderResult(render.depth[:, v0:v1, u0:u1], render.label[:, v0:v1, u0:u1],
                            render.cos_incidence[:, v0:v1, u0:u1])
        out[:, v0:v1, u0:u1] = sensor_depth(crop, config, generator)
        return out
    clean = render.depth.float()
    valid = clean > 0
    cos = render.cos_incidence.float().clamp(0, 1)
    valid &= cos >= config.grazing_min_cos
    # depth edges are where the true surfaces jump (not where the noise is large)
    near, far = _neighbourhood(clean, valid)
    edge = valid & (far - near > config.edge_threshold_m) & (near < 1e3)
    sigma = config.noise_at_1m_m * clean * clean / cos.clamp_min(0.25)
    depth = clean + torch.randn(clean.shape, generator=generator) * sigma
    depth = depth + config.skin_bias_m * is_skin(render.label).float()
    # one uniform draw decides flying (low values, which also give the mixing weight), discarded
    # edges (the next range) and random dropouts (the top of the range)
    draw = torch.rand(depth.shape, generator=generator)
    p_fly = max(config.flying_pixel_probability, 1e-9)
    flying = edge & (draw < config.flying_pixel_probability)
    depth = torch.where(flying, near + (draw / p_fly) * (far - near), depth)
    valid &= ~(edge & ~flying & (draw < config.flying_pixel_probability + config.edge_invalid_probability))
    valid &= draw < 1.0 - config.invalid_fraction
    valid &= (depth >= config.min_m) & (depth <= config.max_m)
    return torch.where(valid, depth, torch.zeros_like(depth))
