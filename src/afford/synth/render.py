"""OpenGL rendering of a :class:`~afford.synth.scene.Scene` on a headless EGL context (moderngl).

The same code runs on Mesa's llvmpipe (CPU) and on a GPU. Views are pinhole cameras with square
pixels at pitch 0: focal length ``f = (W / 2) / tan(hfov / 2)`` pixels, column ``W/2 + f tan(a)``
for a ray ``a`` degrees right of the optical axis, exactly as :mod:`afford.imagery.crop` crops.
Panoramas are six 90-degree cube faces (plus a one-pixel guard band) turned into an
equirectangular image in a shader: centre column along the heading, yaw growing to the right.

Several views of one pose are drawn side by side into one framebuffer and read back at once.
Per view: roads (no depth test, in priority order, one multi-draw), everything else (depth
tested, one multi-draw), moving cars (instanced), then the sky where nothing was drawn.
"""

from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass
from importlib import resources

import numpy as np

from afford._errors import AffordError
from afford.synth import _mesh
from afford.synth.config import SynthConfig
from afford.synth.scene import BUILDING_LAYER, DETAIL_LAYER, Scene, car_mesh
from afford.synth.textures import bike_stencil, noise_rgba

_NEAR_M = 0.25
_MARKING_CODE = {"eu": 0.0, "us": 1.0, "fi": 2.0}  # u_params.z in road.frag
_MAX_FBO_PX = 8192
# Cube faces in the camera frame (x right, y forward, z up): forward, right, up of each face.
_FACES = np.array([
    [[0, 1, 0], [1, 0, 0], [0, 0, 1]], [[1, 0, 0], [0, -1, 0], [0, 0, 1]], [[0, -1, 0], [-1, 0, 0], [0, 0, 1]],
    [[-1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 0, 1], [1, 0, 0], [0, -1, 0]], [[0, 0, -1], [1, 0, 0], [0, 1, 0]],
], dtype=np.float64)  # fmt: skip


class RendererUnavailableError(AffordError, RuntimeError):
    """No OpenGL 3.3+ context could be created (no EGL device, no Mesa): rendering is impossible here."""


def create_context():
    """A headless moderngl context on EGL (llvmpipe on a CPU, the GPU where there is one).

    Raises
    ------
    RendererUnavailableError
        If EGL or a GL 3.3 core context is missing (install Mesa's ``libegl1`` and ``libgl1-mesa-dri``).
    """
    import moderngl

    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as exc:  # moderngl/glcontext raise plain Exception subclasses for every EGL failure
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RendererUnavailableError(
            f"cannot create a headless OpenGL context through EGL ({first}); install Mesa (libegl1, libgl1-mesa-dri)"
        ) from None


@dataclass(frozen=True)
class Lighting:
    """Sky, sun, fog and exposure of one render (all colours linear-ish RGB in [0, 1]).

    ``sun_dir`` points towards the sun (x east, y north, z up); ``fog_density`` is per metre.
    """

    sun_dir: tuple[float, float, float]
    sun_intensity: float
    sun_col: tuple[float, float, float]
    ambient: tuple[float, float, float]
    fog_col: tuple[float, float, float]
    fog_density: float
    zenith: tuple[float, float, float]
    horizon: tuple[float, float, float]
    cloud_cover: float
    haze: float
    dusk: bool
    exposure: float
    cloud_offset: tuple[float, float]


def lighting_for(weather: str, rng: np.random.Generator) -> Lighting:
    """Random lighting of a weather (``clear``, ``overcast``, ``fog``, ``dusk``)."""
    az = rng.uniform(0.0, 2.0 * math.pi)
    elev = math.radians({"clear": rng.uniform(22, 60), "overcast": rng.uniform(20, 50),
                         "fog": rng.uniform(15, 40), "dusk": rng.uniform(1.0, 7.0)}[weather])  # fmt: skip
    sun = (math.sin(az) * math.cos(elev), math.cos(az) * math.cos(elev), math.sin(elev))
    jitter = lambda c, s=0.03: tuple(float(np.clip(v + rng.normal(0, s), 0, 1)) for v in c)  # noqa: E731
    common = {"sun_dir": sun, "exposure": float(rng.uniform(0.92, 1.08)), "cloud_offset": tuple(rng.uniform(0, 1, 2))}
    if weather == "clear":
        return Lighting(sun_intensity=0.75, sun_col=(1.0, 0.96, 0.88), ambient=jitter((0.42, 0.45, 0.5)),
                        fog_col=(0.7, 0.78, 0.88), fog_density=float(rng.uniform(0.0008, 0.0018)),
                        zenith=jitter((0.22, 0.42, 0.78)), horizon=jitter((0.7, 0.8, 0.92)),
                        cloud_cover=float(rng.uniform(0.05, 0.4)), haze=0.08, dusk=False, **common)  # fmt: skip
    if weather == "overcast":
        grey = float(rng.uniform(0.66, 0.8))
        return Lighting(sun_intensity=0.12, sun_col=(1.0, 1.0, 1.0), ambient=(grey, grey + 0.01, grey + 0.02),
                        fog_col=(grey, grey + 0.01, grey + 0.02), fog_density=float(rng.uniform(0.002, 0.004)),
                        zenith=(grey - 0.12, grey - 0.1, grey - 0.07), horizon=(grey, grey + 0.01, grey + 0.02),
                        cloud_cover=0.95, haze=0.3, dusk=False, **common)  # fmt: skip
    if weather == "fog":
        grey = float(rng.uniform(0.7, 0.8))
        return Lighting(sun_intensity=0.05, sun_col=(1.0, 1.0, 1.0), ambient=(grey, grey + 0.01, grey + 0.02),
                        fog_col=(grey, grey + 0.01, grey + 0.02), fog_density=float(rng.uniform(0.012, 0.028)),
                        zenith=(grey, grey + 0.01, grey + 0.02), horizon=(grey, grey + 0.01, grey + 0.02),
                        cloud_cover=1.0, haze=0.95, dusk=False, **common)  # fmt: skip
    if weather == "dusk":
        return Lighting(sun_intensity=0.55, sun_col=(1.0, 0.55, 0.3), ambient=jitter((0.3, 0.29, 0.38)),
                        fog_col=(0.5, 0.4, 0.45), fog_density=float(rng.uniform(0.0015, 0.003)),
                        zenith=jitter((0.12, 0.16, 0.34)), horizon=jitter((0.92, 0.56, 0.36)),
                        cloud_cover=float(rng.uniform(0.1, 0.5)), haze=0.15, dusk=True, **common)  # fmt: skip
    raise ValueError(f"unknown weather {weather!r}")


def perspective(fx_ndc: float, fy_ndc: float, near: float, far: float) -> np.ndarray:
    """OpenGL projection with NDC scale ``fx_ndc`` = 1 / tan(hfov / 2) (and ``fy_ndc`` vertically)."""
    p = np.zeros((4, 4))
    p[0, 0], p[1, 1] = fx_ndc, fy_ndc
    p[2, 2], p[2, 3] = (far + near) / (near - far), 2.0 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


def view_rotation(forward: np.ndarray, right: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-eye rotation (camera-relative positions): eye x = right, y = up, looking down -z."""
    v = np.eye(4)
    v[0, :3], v[1, :3], v[2, :3] = right, up, -np.asarray(forward)
    return v


def camera_basis(yaw_grid_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward, right, up unit vectors (world x east, y north, z up) of a level camera at a grid yaw."""
    h = math.radians(yaw_grid_deg)
    return np.array([math.sin(h), math.cos(h), 0.0]), np.array([math.cos(h), -math.sin(h), 0.0]), np.array([0.0, 0.0, 1.0])


class Renderer:
    """Draws one scene; owns a GL context, its buffers and framebuffers. Not for concurrent use.

    Calls are serialized with a lock and make the context current in the calling thread, so a
    renderer may be used from a worker thread, one call at a time. Do not fork a process that holds one.
    """

    def __init__(self, scene: Scene, config: SynthConfig, *, ctx=None):
        import moderngl

        self._mgl = moderngl
        self.scene = scene
        self.config = config
        self.ctx = ctx or create_context()
        self._lock = threading.Lock()
        self._fbos: dict[tuple[int, int, bool], object] = {}
        self._closed = False
        # EGL makes a new context current in the creating thread, where it would stay: another thread
        # could then not make it current (EGL_BAD_ACCESS, which glcontext ignores) and its GL calls fail.
        # The block's exit leaves it current nowhere.
        with self._lock, self.ctx:
            self._build_programs()
            self._upload()

    # ------------------------------------------------------------------ setup
    def _build_programs(self) -> None:
        src = resources.files("afford.synth") / "shaders"
        read = lambda name: (src / name).read_text(encoding="utf-8")  # noqa: E731
        head = "#version 330\n" + read("common.glsl")
        prog = lambda v, f: self.ctx.program(vertex_shader=head + read(v), fragment_shader=head + read(f))  # noqa: E731
        self.p_road = prog("road.vert", "road.frag")
        self.p_lit = prog("lit.vert", "lit.frag")
        self.p_car = prog("car.vert", "lit.frag")
        self.p_sky = prog("sky.vert", "sky.frag")
        self.p_equi = prog("sky.vert", "equirect.frag")
        for p in (self.p_road, self.p_lit, self.p_car, self.p_sky):
            p["Frame"].binding = 0
            if "u_noise" in p:
                p["u_noise"].value = 0
        self.p_road["u_bike"].value = 1
        self.p_equi["u_atlas"].value = 2

    def _upload(self) -> None:
        ctx, s = self.ctx, self.scene
        mgl = self._mgl
        self.ubo = ctx.buffer(reserve=68 * 4)
        self.ubo.bind_to_uniform_block(0)
        self.noise = ctx.texture((256, 256), 4, noise_rgba(256, seed=self.config.seed).tobytes())
        self.noise.build_mipmaps()
        self.noise.filter = (mgl.LINEAR_MIPMAP_NEAREST, mgl.LINEAR)  # trilinear costs llvmpipe twice the taps; noise hides mip steps
        self.noise.repeat_x = self.noise.repeat_y = True
        bike = bike_stencil()
        self.bike = ctx.texture((bike.shape[1], bike.shape[0]), 1, np.ascontiguousarray(bike).tobytes())
        self.bike.build_mipmaps()
        self.bike.filter = (mgl.LINEAR_MIPMAP_LINEAR, mgl.LINEAR)
        self.bike.repeat_x = self.bike.repeat_y = False
        road = s.road if len(s.road) else np.zeros(3, _mesh.ROAD_DTYPE)
        lit = s.lit if len(s.lit) else np.zeros(3, _mesh.LIT_DTYPE)
        road_index = s.road_index if len(s.road_index) else np.zeros(3, np.uint32)
        lit_index = s.lit_index if len(s.lit_index) else np.zeros(3, np.uint32)
        self.vbo_road = ctx.buffer(road.tobytes())
        self.vbo_lit = ctx.buffer(lit.tobytes())
        self.ibo_road = ctx.buffer(road_index.astype(np.uint32).tobytes())
        self.ibo_lit = ctx.buffer(lit_index.astype(np.uint32).tobytes())
        self.vao_road = ctx.vertex_array(self.p_road, [(self.vbo_road, "2f 2f 4f 4f 4f", "in_pos", "in_uv", "in_a1", "in_a2", "in_a3")],
                                         index_buffer=self.ibo_road, index_element_size=4)  # fmt: skip
        self.vao_lit = ctx.vertex_array(self.p_lit, [(self.vbo_lit, "3f 4f1 4f 4f", "in_pos", "in_col", "in_uv", "in_mat")],
                                        index_buffer=self.ibo_lit, index_element_size=4)  # fmt: skip
        tris, part = car_mesh()
        car = np.column_stack([tris.reshape(-1, 3), np.repeat(part, 3)]).astype("f4")
        self.vbo_car = ctx.buffer(car.tobytes())
        self.n_car_vertices = len(car)
        self.max_cars = 256
        self.inst = ctx.buffer(reserve=self.max_cars * 20)
        self.vao_car = ctx.vertex_array(self.p_car, [(self.vbo_car, "3f 1f", "in_pos", "in_part"), (self.inst, "4f 4f1/i", "in_inst", "in_icol")])
        self.vao_sky = ctx.vertex_array(self.p_sky, [])
        self.vao_equi = ctx.vertex_array(self.p_equi, [])
        self.ind_road = ctx.buffer(reserve=max(len(s.road_ranges), 1) * 20)
        self.ind_road2 = ctx.buffer(reserve=max(len(s.road_ranges), 1) * 20)
        self.ind_lit = ctx.buffer(reserve=max(len(s.lit_ranges), 1) * 20)
        self.ind_lit2 = ctx.buffer(reserve=max(len(s.lit_ranges), 1) * 20)

    def _fbo(self, size: tuple[int, int], *, texture: bool = False):
        key = (size[0], size[1], texture)
        if key not in self._fbos:
            color = self.ctx.texture(size, 4) if texture else self.ctx.renderbuffer(size, 4)
            if texture:
                color.filter = (self._mgl.LINEAR, self._mgl.LINEAR)
            self._fbos[key] = self.ctx.framebuffer(color_attachments=[color], depth_attachment=self.ctx.depth_renderbuffer(size))
        return self._fbos[key]

    # ------------------------------------------------------------------ drawing
    def render_views(self, x_m: float, y_m: float, yaws_grid_deg, lighting: Lighting, traffic: tuple[np.ndarray, np.ndarray],
                     *, size: tuple[int, int] = (227, 227), fov_deg: float = 100.0) -> np.ndarray:
        """Perspective views ``(N, H, W, 3)`` uint8 RGB from ``(x_m, y_m)`` at grid yaws (degrees, pitch 0).

        ``traffic`` is ``(instances (k, 4) frame x, y, heading_rad, 0; colours (k, 4) uint8)`` (:meth:`Scene.traffic_near`).
        """
        w, h = int(size[0]), int(size[1])
        yaws = np.atleast_1d(np.asarray(yaws_grid_deg, dtype=np.float64))
        fx = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
        proj = perspective(fx, fx * w / h, _NEAR_M, self.config.draw_distance_m + 200.0)
        per_batch = max(1, _MAX_FBO_PX // w)
        out = np.empty((len(yaws), h, w, 3), dtype=np.uint8)
        half_fov = fov_deg / 2.0 + 2.0
        with self._current():
            self._set_traffic(traffic)
            for b0 in range(0, len(yaws), per_batch):
                chunk = yaws[b0 : b0 + per_batch]
                fbo = self._fbo((w * len(chunk), h))
                fbo.use()
                fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
                for i, yaw in enumerate(chunk):
                    fwd, right, up = camera_basis(float(yaw))
                    vp = proj @ view_rotation(fwd, right, up)
                    visible = self.scene.visible_tiles(x_m, y_m, self.config.draw_distance_m, float(yaw), half_fov)
                    self._draw((i * w, 0, w, h), vp, self._relative(x_m, y_m), lighting, *visible, len(traffic[0]))
                img = np.frombuffer(fbo.read(components=3, alignment=1), np.uint8).reshape(h, w * len(chunk), 3)[::-1]
                out[b0 : b0 + len(chunk)] = img.reshape(h, len(chunk), w, 3).transpose(1, 0, 2, 3)
        return out

    def render_panorama(self, x_m: float, y_m: float, heading_grid_deg: float, lighting: Lighting,
                        traffic: tuple[np.ndarray, np.ndarray], *, size: tuple[int, int]) -> np.ndarray:
        """Equirectangular panorama ``(H, W, 3)`` uint8 RGB; its centre column looks along ``heading_grid_deg``."""
        pw, ph = int(size[0]), int(size[1])
        face = int(4 * math.ceil(pw / math.pi / 4))  # cube face density matches the panorama's at the equator
        tile = face + 2
        proj = perspective(face / tile, face / tile, _NEAR_M, self.config.draw_distance_m + 200.0)
        cam_f, cam_r, cam_u = camera_basis(heading_grid_deg)
        basis = np.stack([cam_r, cam_f, cam_u])  # camera-frame (x right, y forward, z up) -> world
        with self._current():
            self._set_traffic(traffic)
            atlas = self._fbo((3 * tile, 2 * tile), texture=True)
            atlas.use()
            atlas.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
            for k, (f, r, u) in enumerate(_FACES):
                vp = proj @ view_rotation(f @ basis, r @ basis, u @ basis)
                visible = self._face_tiles(k, x_m, y_m, heading_grid_deg)
                self._draw(((k % 3) * tile, (k // 3) * tile, tile, tile), vp, self._relative(x_m, y_m), lighting, *visible,
                           len(traffic[0]))  # fmt: skip
            pano = self._fbo((pw, ph))
            pano.use()
            self.ctx.viewport = (0, 0, pw, ph)
            self.ctx.disable(self._mgl.DEPTH_TEST)
            atlas.color_attachments[0].use(location=2)
            self.p_equi["u_size"].value = (float(pw), float(ph))
            self.p_equi["u_face"].value = float(face)
            for name, col in (("u_fwd", 0), ("u_right", 1), ("u_up", 2)):
                self.p_equi[name].write(_FACES[:, col].astype("f4").tobytes())
            self.vao_equi.render(self._mgl.TRIANGLES, vertices=3)
            img = np.frombuffer(pano.read(components=3, alignment=1), np.uint8).reshape(ph, pw, 3)[::-1]
        return np.ascontiguousarray(img)

    def _face_tiles(self, k: int, x_m: float, y_m: float, heading_grid_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Tiles a cube face can see: side faces cover +-45 deg of azimuth (+ guard band); the up face
        sees only what rises above 45 deg elevation (near), the down face only the ground within a few metres.
        """
        if k < 4:
            return self.scene.visible_tiles(x_m, y_m, self.config.draw_distance_m, heading_grid_deg + 90.0 * k, 47.0)
        mask, dist = self.scene.visible_tiles(x_m, y_m, self.config.draw_distance_m)
        return mask & (dist <= (150.0 if k == 4 else 25.0)), dist

    def _set_traffic(self, traffic: tuple[np.ndarray, np.ndarray]) -> None:
        inst, colours = traffic
        k = min(len(inst), self.max_cars)
        if k:
            data = np.zeros(k, dtype=[("i", "f4", 4), ("c", "u1", 4)])
            data["i"], data["c"] = inst[:k], colours[:k]
            data["i"][:, :2] = np.asarray(inst[:k, :2], np.float64) - self.scene.origin  # float64 until relative
            self.inst.write(data.tobytes())

    def _relative(self, x_m: float, y_m: float) -> tuple[float, float]:
        """A frame position relative to the scene's origin, as the vertices are (in float64, before float32)."""
        return float(x_m) - float(self.scene.origin[0]), float(y_m) - float(self.scene.origin[1])

    def _draw(self, viewport, vp: np.ndarray, cam_xy, lighting: Lighting, visible: np.ndarray, tile_dist: np.ndarray, n_cars: int) -> None:
        mgl, ctx, s = self._mgl, self.ctx, self.scene
        ctx.viewport = viewport
        self.ubo.write(self._frame_block(vp, cam_xy, lighting))
        self.noise.use(location=0)
        self.bike.use(location=1)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE)
        ctx.depth_func = "1"  # road strips: painter's order, coplanar, priority by road class
        roads = s.road_ranges[visible[s.road_ranges[:, 0]]]
        _multi_draw(self.vao_road, self.ind_road, roads[roads[:, 3] > 0])
        ctx.depth_func = "<"  # then plain asphalt below them, where no strip is
        _multi_draw(self.vao_road, self.ind_road2, roads[roads[:, 3] == 0])
        # Near tiles first so that early depth testing rejects what they hide; small objects only when near.
        rows = s.lit_ranges[visible[s.lit_ranges[:, 0]]]
        rows = rows[np.argsort(tile_dist[rows[:, 0]], kind="stable")]
        rows = rows[(rows[:, 3] != DETAIL_LAYER) | (tile_dist[rows[:, 0]] <= self.config.detail_distance_m)]
        buildings = rows[:, 3] == BUILDING_LAYER
        _multi_draw(self.vao_lit, self.ind_lit, rows[~buildings])
        ctx.enable(mgl.CULL_FACE)
        _multi_draw(self.vao_lit, self.ind_lit2, rows[buildings])
        ctx.disable(mgl.CULL_FACE)
        if n_cars:
            self.vao_car.render(mgl.TRIANGLES, vertices=self.n_car_vertices, instances=min(n_cars, self.max_cars))
        ctx.depth_func = "<="
        self.vao_sky.render(mgl.TRIANGLES, vertices=3)

    def _frame_block(self, vp: np.ndarray, cam_xy, lt: Lighting) -> bytes:
        cam_h = self.config.camera_height_m
        rows = [
            vp.T.reshape(-1), np.linalg.inv(vp).T.reshape(-1),
            [cam_xy[0], cam_xy[1], cam_h, cam_h], [*lt.sun_dir, lt.sun_intensity], [*lt.sun_col, 0.0],
            [*lt.ambient, 0.0], [*lt.fog_col, lt.fog_density], [*lt.zenith, lt.cloud_cover], [*lt.horizon, lt.haze],
            [1.0 if lt.dusk else 0.0, lt.exposure, _MARKING_CODE[self.config.markings], self.config.lane_width_m],
            [lt.cloud_offset[0], lt.cloud_offset[1], 0.0, 0.0],
        ]  # fmt: skip
        return np.concatenate([np.asarray(r, dtype=np.float64).reshape(-1) for r in rows]).astype("f4").tobytes()

    @contextlib.contextmanager
    def _current(self):
        """Hold the lock with the context current; a closed renderer raises instead of touching freed GL."""
        with self._lock:
            if self._closed:
                raise RuntimeError("this Renderer is closed; make a new one (SynthSource does so by itself)")
            with self.ctx:
                yield

    def close(self) -> None:
        """Release the GL context and everything in it; a second call does nothing."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            with self.ctx:  # the framebuffers are deleted in this context, not whichever is current here
                for fbo in self._fbos.values():
                    fbo.release()
                self._fbos.clear()
            self.ctx.release()


def _multi_draw(vao, indirect, rows: np.ndarray) -> None:
    """Draw index ranges ``(tile, first, count, ...)`` in order with one glMultiDrawElementsIndirect."""
    if not len(rows):
        return
    # DrawElementsIndirectCommand: count, instance count, first index, base vertex, base instance.
    cmd = np.zeros((len(rows), 5), dtype=np.uint32)
    cmd[:, 0], cmd[:, 1], cmd[:, 2] = rows[:, 2], 1, rows[:, 1]
    indirect.write(cmd.tobytes())
    vao.render_indirect(indirect, count=len(rows))
