"""The simulated RGB-D camera: pinhole model, mounting, ray casting onto the height field,
and the registered depth cloud.

Rays are cast at ``1 / render_scale`` of the output resolution (internal pixel ``(i, j)`` is the
ray through output pixel ``(s*i + (s-1)/2, s*j + (s-1)/2)``, exactly the sample positions that
``cv2.resize(..., INTER_LINEAR)`` interpolates between), in two passes:

1. a coarse pass (every ``coarse``-th ray) marches geometrically growing steps from ``near``
   until the ray dips below the surface;
2. every ray starts just before the smallest coarse depth around it, marches short steps to the
   crossing and refines it by false position.

The depth ``t`` is the optical-frame z (rays are ``R (x_n, y_n, 1)``), so a hit point is
``o + t * d`` in the world and ``t * (x_n, y_n, 1)`` in the camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ctl_data.sim.world import DETAIL_RES, World, grain_texture, sample_cells

# base_link axes -> optical axes (z forward, x right, y down)
_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def pose_matrix(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """4x4 world_T_base from position and ZYX Euler angles."""
    m = np.eye(4)
    m[:3, :3] = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    m[:3, 3] = (x, y, z)
    return m


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation -> (x, y, z, w) with w >= 0."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    qa = np.asarray(q, np.float64)
    qa /= np.linalg.norm(qa)
    if qa[3] < 0:
        qa = -qa
    return float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])


@dataclass(frozen=True)
class CameraSpec:
    """Intrinsics, mounting and rendering settings of the RGB-D camera."""

    width: int = 640
    height: int = 360
    hfov_deg: float = 70.0
    mount_xyz: tuple[float, float, float] = (0.30, 0.0, 0.45)  # in base_link, m
    mount_pitch_deg: float = 20.0  # looking down
    render_scale: int = 2  # rays at 1/scale of the output resolution, bilinear up-sampled
    coarse: int = 4  # coarse-pass ray spacing (in internal pixels)
    near: float = 0.2  # m, optical z
    far: float = 40.0
    coarse_ratio: float = 1.06  # geometric step growth of the coarse pass
    fine_ratio: float = 1.03  # of the fine pass
    fine_start: float = 0.85  # fine rays start at this fraction of the nearest coarse depth
    cloud_max_range: float = 10.0  # m, optical z
    cloud_stride: int = 2  # cloud from every ray with (i + j) % stride == 0 ...
    cloud_max_points: int = 20000  # ... thinned evenly (in image order) to at most this many
    depth_noise_c: float = 0.003  # sigma_z = sigma0 + c * z^2
    depth_noise_0: float = 0.002
    jpeg_quality: int = 88

    @property
    def k(self) -> np.ndarray:
        f = (self.width / 2.0) / np.tan(np.radians(self.hfov_deg) / 2.0)
        return np.array([[f, 0, (self.width - 1) / 2.0], [0, f, (self.height - 1) / 2.0],
                         [0, 0, 1.0]])

    @property
    def base_T_camera(self) -> np.ndarray:
        """4x4 base_link -> camera optical frame (what /tf_static carries)."""
        m = np.eye(4)
        m[:3, :3] = rot_y(np.radians(self.mount_pitch_deg)) @ _OPTICAL
        m[:3, 3] = self.mount_xyz
        return m

    def internal_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """Output-pixel coordinates (u, v) of the internal rays, each (h, w)."""
        s = self.render_scale
        w, h = self.width // s, self.height // s
        u = s * np.arange(w) + (s - 1) / 2.0
        v = s * np.arange(h) + (s - 1) / 2.0
        return np.meshgrid(u, v)


@dataclass
class Frame:
    """One rendered camera frame."""

    rgb: np.ndarray  # (H, W, 3) uint8, output resolution
    depth: np.ndarray  # (h, w) float32 optical z of the internal rays, inf = sky / beyond far
    points: np.ndarray  # (N, 3) float32 cloud in the optical frame (noisy)
    colors: np.ndarray  # (N, 3) uint8 RGB of each cloud point


class Renderer:
    """Casts the camera's rays into a world. Reusable across frames of one world."""

    def __init__(self, world: World, spec: CameraSpec) -> None:
        self.world, self.spec = world, spec
        uu, vv = spec.internal_pixels()
        k = spec.k
        self.uv = (uu, vv)
        self.rays_cam = np.stack(
            [(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], axis=-1
        ).astype(np.float32)  # (h, w, 3)
        self.shape = uu.shape
        self.surface = world.surface
        self.lit = world.lit
        self.grain = grain_texture()
        lt = world.lighting
        self.sky_zenith = np.asarray(lt.sky_zenith, np.float32) / 255.0
        self.sky_horizon = np.asarray(lt.sky_horizon, np.float32) / 255.0
        self.haze = lt.haze_m
        self._inv_res = 1.0 / world.resolution
        ii, jj = np.indices(self.shape)
        # the rays a cloud point may come from (every cloud_stride-th, flat image order)
        self.cloud_rays = ((ii + jj) % spec.cloud_stride == 0).reshape(-1)

    # -- marching -------------------------------------------------------------------------------
    def _f(self, o: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Height of the ray above the surface at depth t (o: (3,) cells/m, d: (3, n), t: (n,)).

        ``o`` and ``d`` are given in cell units for x, y (column, row) and metres for z.
        """
        return (o[2] + t * d[2]) - sample_cells(self.surface, o[0] + t * d[0], o[1] + t * d[1])

    def _to_cells(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and directions (n, 3) -> cell-unit origin and (3, n) float32."""
        inv = self._inv_res
        oc = np.array([(o[0] - self.world.origin[0]) * inv, (o[1] - self.world.origin[1]) * inv,
                       o[2]], np.float32)
        dc = np.empty((3, len(d)), np.float32)
        dc[0] = d[:, 0] * inv
        dc[1] = d[:, 1] * inv
        dc[2] = d[:, 2]
        return oc, dc

    def _march(self, o: np.ndarray, d: np.ndarray, t0: np.ndarray, ratio: float,
               max_steps: int) -> np.ndarray:
        """First crossing of each ray beyond t0 (geometric steps, false-position refine).

        Every ray is marched on its own (elementwise arithmetic and a per-point lookup), so a
        ray's result does not depend on which other rays are marched with it. Rays that have
        crossed (or passed ``far``) are dropped from the working arrays only once a quarter of
        them is done: fewer copies than compacting at every step, the same values."""
        far = np.float32(self.spec.far)
        n = len(t0)
        hit = np.full(n, np.inf, np.float32)
        tp = t0.astype(np.float32)
        fp = self._f(o, d, tp)
        under = fp <= 0  # already below the surface at t0: take t0 (rare)
        hit[under] = tp[under]
        act = np.flatnonzero(~under)  # the ray of each working entry
        tp, fp, da = tp[act], fp[act], d[:, act]
        bracket = np.empty((4, n), np.float32)  # per ray: t, f before and after its crossing
        got = np.zeros(n, bool)
        live = np.ones(len(act), bool)  # working entries still marching
        n_live = len(act)
        r32, step0 = np.float32(ratio), np.float32(0.01)
        for _ in range(max_steps):
            if n_live == 0:
                break
            tn = tp * r32 + step0
            fn = self._f(o, da, tn)
            crossed = fn <= 0
            out = (crossed | (tn >= far)) & live
            k = np.flatnonzero(crossed & live)
            if k.size:
                ray = act[k]
                bracket[0, ray], bracket[1, ray] = tp[k], fp[k]
                bracket[2, ray], bracket[3, ray] = tn[k], fn[k]
                got[ray] = True
            tp, fp = tn, fn
            n_out = int(np.count_nonzero(out))
            if n_out:
                live &= ~out
                n_live -= n_out
                if len(live) - n_live > len(live) // 4:
                    keep = np.flatnonzero(live)
                    act, tp, fp, da = act[keep], tp[keep], fp[keep], da[:, keep]
                    live = np.ones(len(keep), bool)
        ii = np.flatnonzero(got)
        if ii.size:
            a, fa, b, fb = bracket[0, ii], bracket[1, ii], bracket[2, ii], bracket[3, ii]
            dd = d[:, ii]
            for _ in range(3):  # false position; the bracket [a, b] stays valid
                m = b - fb * (b - a) / np.minimum(fb - fa, np.float32(-1e-9))
                m = np.clip(m, a, b)
                fm = self._f(o, dd, m)
                below = fm <= 0
                b = np.where(below, m, b)
                fb = np.where(below, fm, fb)
                a = np.where(below, a, m)
                fa = np.where(below, fa, fm)
            hit[ii] = b - fb * (b - a) / np.minimum(fb - fa, np.float32(-1e-9))
        return hit

    def depth(self, world_T_cam: np.ndarray, cloud_only: bool = False
              ) -> tuple[np.ndarray, np.ndarray]:
        """Optical-z depth of every internal ray (inf: no hit) and the world ray directions.

        ``cloud_only``: march only the rays the cloud can take (:meth:`cloud`): those of the
        cloud's stride whose fine pass starts within ``cloud_max_range`` (a ray's depth is never
        below its start); every other ray is left at inf. The rays marched get the values the
        full pass gives them (each ray is marched on its own)."""
        sp = self.spec
        rot = world_T_cam[:3, :3].astype(np.float32)
        o = world_T_cam[:3, 3].astype(np.float64)
        d = self.rays_cam @ rot.T  # (h, w, 3)
        h, w = self.shape
        c = sp.coarse
        dc = d[c // 2 :: c, c // 2 :: c]
        ch, cw = dc.shape[:2]
        oc, dcc = self._to_cells(o, dc.reshape(-1, 3))
        coarse = self._march(oc, dcc, np.full(ch * cw, sp.near, np.float32),
                             sp.coarse_ratio, 160).reshape(ch, cw)
        coarse_min = cv2.erode(coarse, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        ci = np.minimum(np.arange(h) // c, ch - 1)
        cj = np.minimum(np.arange(w) // c, cw - 1)
        start = coarse_min[ci[:, None], cj[None, :]] * np.float32(sp.fine_start)
        start = np.maximum(start, np.float32(sp.near))
        s0 = start.reshape(-1)
        out = np.full(h * w, np.inf, np.float32)
        if cloud_only:  # a margin above the range: the refined depth may fall an ulp below start
            live = np.flatnonzero(self.cloud_rays & (s0 <= np.float32(sp.cloud_max_range * 1.001)))
        else:
            live = np.flatnonzero(np.isfinite(s0))
        _, dfc = self._to_cells(o, d.reshape(-1, 3)[live])
        out[live] = self._march(oc, dfc, s0[live], sp.fine_ratio, 80)
        return out.reshape(h, w), d

    # -- colour ---------------------------------------------------------------------------------
    def _shade_hits(self, o: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Colour (n, 3) float32 of rays (directions (n, 3)) that hit the surface at depth t
        (n,): lit texture, grain, haze; each ray on its own."""
        x = o[0] + t * d[:, 0]
        y = o[1] + t * d[:, 1]
        c = ((x - self.world.origin[0]) * self._inv_res).astype(np.float32)
        r = ((y - self.world.origin[1]) * self._inv_res).astype(np.float32)
        tex = sample_cells(self.lit, c, r)
        dist = t * np.linalg.norm(d, axis=1)
        n = self.grain.shape[0]
        gu = np.mod(x / DETAIL_RES, n).astype(np.float32)
        gv = np.mod(y / DETAIL_RES, n).astype(np.float32)
        grain = sample_cells(self.grain, gu, gv, cv2.BORDER_WRAP)
        amp = tex[:, 3] * np.clip(1.5 - dist / 8.0, 0.0, 1.0)
        fog = (1.0 - np.exp(-dist / self.haze))[:, None]
        out = tex[:, :3] * (1.0 + amp * grain)[:, None] * (1 - fog) + self.sky_horizon * fog
        return out.astype(np.float32, copy=False)

    def shade(self, o: np.ndarray, d: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Colour (h, w, 3) float32 of every internal ray: lit texture, haze, sky."""
        h, w = depth.shape
        flat_d = d.reshape(-1, 3)
        dep = depth.reshape(-1)
        hit = np.isfinite(dep)
        col = np.empty((h * w, 3), np.float32)
        col[hit] = self._shade_hits(o, flat_d[hit], dep[hit])
        dn = flat_d[~hit]
        elev = np.clip(dn[:, 2] / np.linalg.norm(dn, axis=1), 0.0, 1.0)[:, None] ** 0.6
        col[~hit] = self.sky_horizon * (1 - elev) + self.sky_zenith * elev
        return col.reshape(h, w, 3)

    @staticmethod
    def _to_uint8(col: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.clip(col * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return out

    def _cloud(self, depth: np.ndarray, rng: np.random.Generator | None, noise: bool
               ) -> tuple[np.ndarray, np.ndarray]:
        """The cloud's rays (flat indices, image order) and their noisy points (N, 3)."""
        sp = self.spec
        flat_depth = depth.reshape(-1)
        sel = np.flatnonzero(self.cloud_rays & (flat_depth <= sp.cloud_max_range))
        if len(sel) > sp.cloud_max_points:  # thinned evenly in image order
            sel = sel[np.linspace(0, len(sel) - 1, sp.cloud_max_points).astype(np.int64)]
        z = flat_depth[sel]
        if noise:
            rng = rng if rng is not None else np.random.default_rng(0)
            sigma = sp.depth_noise_0 + sp.depth_noise_c * z * z
            zn = z + sigma * rng.standard_normal(z.shape).astype(np.float32)
            zn = np.maximum(zn, 0.05)
        else:
            zn = z
        pts = self.rays_cam.reshape(-1, 3)[sel] * zn[:, None]
        return sel, pts.astype(np.float32)

    def render(self, world_T_cam: np.ndarray, rng: np.random.Generator | None = None,
               noise: bool = True) -> Frame:
        """Image, depth and the registered noisy cloud seen from ``world_T_cam``."""
        sp = self.spec
        depth, d = self.depth(world_T_cam)
        col = self.shade(world_T_cam[:3, 3], d, depth)
        small = self._to_uint8(col)
        if sp.render_scale > 1:
            rgb = cv2.resize(small, (sp.width, sp.height), interpolation=cv2.INTER_LINEAR)
        else:
            rgb = small
        sel, pts = self._cloud(depth, rng, noise)
        return Frame(rgb=rgb, depth=depth, points=pts, colors=small.reshape(-1, 3)[sel])

    def cloud(self, world_T_cam: np.ndarray, rng: np.random.Generator | None = None,
              noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The cloud of :meth:`render` alone: its points (N, 3) and colours (N, 3), the same
        values, drawing the same noise from ``rng``, without the image. Only the rays the cloud
        can take are marched, and only its points are shaded (a frame whose image nobody reads:
        closed-loop navigation between two images of ``visual.rate_hz``)."""
        depth, d = self.depth(world_T_cam, cloud_only=True)
        sel, pts = self._cloud(depth, rng, noise)
        col = self._shade_hits(world_T_cam[:3, 3], d.reshape(-1, 3)[sel], depth.reshape(-1)[sel])
        return pts, self._to_uint8(col)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - cv2 failing on a plain uint8 image
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
