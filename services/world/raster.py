"""Depth and geometry index per pixel by OpenGL rasterisation, without a display.

Mesa's software rasteriser (llvmpipe) behind EGL renders the canopy's triangles with a
pinhole projection built from the intrinsics, so each pixel centre is sampled as a ray
through it would be: the fragment shader writes the camera-frame z of the surface
(interpolated perspective-correctly, so exact on each flat triangle) and the geometry
index of the nearest surface (depth test). It is a per-pixel rendering, like casting one
ray per pixel, at about a third of that cost on this machine's two cores (see `leafbot
bench camera`).

Needs the `moderngl` package and the EGL and Mesa libraries (Debian: libegl1,
libgl1-mesa-dri); without them `Rasteriser` raises `RasterUnavailableError` saying which
step failed.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Sequence

import numpy as np

_VERTEX = """
#version 330
uniform mat4 clip_from_base;
uniform mat4 camera_from_base;
in vec3 in_pos;
in float in_gid;
out float v_z;
flat out float v_gid;
void main() {
    v_z = (camera_from_base * vec4(in_pos, 1.0)).z;
    v_gid = in_gid;
    gl_Position = clip_from_base * vec4(in_pos, 1.0);
}
"""

_FRAGMENT = """
#version 330
in float v_z;
flat in float v_gid;
out vec2 out_z_gid;
void main() { out_z_gid = vec2(v_z, v_gid); }
"""

# Clip planes: nearer than any valid D435i depth, further than any background.
NEAR_M = 0.01
FAR_M = 1000.0

# Reentrant: a renderer collected (its __del__ frees buffers) while this thread holds it.
_lock = threading.RLock()
_shared: tuple[object, object] | None = None  # (context, program), one per process
_failure: str | None = None


def _context() -> tuple[object, object]:
    """The process's EGL context and shader program (made on first use)."""
    global _shared, _failure
    if _shared is None:
        if _failure is not None:
            raise RasterUnavailableError(_failure)
        try:
            import moderngl

            ctx = moderngl.create_standalone_context(backend="egl")
            prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        except Exception as exc:  # ImportError, or EGL / Mesa missing or refusing
            _failure = f"OpenGL through EGL is not available ({type(exc).__name__}: {exc})"
            raise RasterUnavailableError(_failure) from exc
        _shared = (ctx, prog)
    return _shared


class RasterUnavailableError(RuntimeError):
    """moderngl, EGL or Mesa is missing (the message says which step failed)."""


def projection(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """Clip-from-camera matrix of a pinhole camera (x right, y down, z forward): pixel
    (row, col) at image point (col, row), its centre sampled. GL's window row 0 is taken
    as image row 0, so the framebuffer reads back in image order (no flip)."""
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * fx / width
    p[0, 2] = 2.0 * (cx + 0.5) / width - 1.0
    p[1, 1] = 2.0 * fy / height
    p[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    p[2, 2] = (FAR_M + NEAR_M) / (FAR_M - NEAR_M)
    p[2, 3] = -2.0 * FAR_M * NEAR_M / (FAR_M - NEAR_M)
    p[3, 2] = 1.0
    return p


class Rasteriser:
    """The triangles of several geometries, rendered together; each geometry's fragments
    carry its integer value (below 2^24 in magnitude). `set_active` sets the values and
    which geometries are drawn (removed leaves are left out). Not for use across `fork`."""

    def __init__(self, meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        with _lock:
            ctx, prog = _context()
            self._ctx, self._prog = ctx, prog
            verts = [np.asarray(v, np.float32).reshape(-1, 3) for v, _ in meshes]
            starts = np.cumsum([0, *(len(v) for v in verts)])
            self._vertex_mesh = np.repeat(np.arange(len(meshes)), np.diff(starts))
            self._positions = np.concatenate(verts) if verts else np.zeros((0, 3), np.float32)
            self._triangles = [
                np.asarray(t, np.uint32).reshape(-1, 3) + np.uint32(s)
                for (_, t), s in zip(meshes, starts[:-1], strict=True)
            ]
            self._vbo = None
            self._ibo = None
            self._vao = None
            self._n_indices = 0
            self._fbos: dict[tuple[int, int], tuple[object, np.ndarray]] = {}
            self._no_hit = -1
        self.set_active(np.arange(len(meshes)), np.ones(len(meshes), bool), -1)

    def set_active(self, value_of_mesh: np.ndarray, drawn: np.ndarray, no_hit: int) -> None:
        """Mesh i's pixels get `value_of_mesh[i]`, where `drawn[i]`; pixels with nothing
        drawn get `no_hit`."""
        value_of_mesh = np.asarray(value_of_mesh)
        self._no_hit = int(no_hit)
        data = np.empty((len(self._positions), 4), np.float32)
        data[:, :3] = self._positions
        data[:, 3] = value_of_mesh[self._vertex_mesh]
        tris = [t for t, d in zip(self._triangles, drawn, strict=True) if d]
        indices = np.concatenate(tris) if tris else np.zeros((0, 3), np.uint32)
        with _lock, self._ctx:  # type: ignore[attr-defined]
            self._release_buffers()
            self._n_indices = indices.size
            if self._n_indices == 0:
                return
            ctx = self._ctx
            self._vbo = ctx.buffer(data.tobytes())  # type: ignore[attr-defined]
            self._ibo = ctx.buffer(indices.astype(np.uint32).tobytes())  # type: ignore[attr-defined]
            self._vao = ctx.vertex_array(  # type: ignore[attr-defined]
                self._prog, [(self._vbo, "3f 1f", "in_pos", "in_gid")], self._ibo
            )

    def render(
        self,
        origin: np.ndarray,
        rot: np.ndarray,
        intrinsics: tuple[float, float, float, float, int, int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """z-depth (inf where nothing is drawn) and value (int32; `no_hit` there) per
        pixel, for a camera at `origin` with camera-to-base rotation `rot`."""
        import moderngl

        fx, fy, cx, cy, w, h = intrinsics
        camera_from_base = np.eye(4)
        camera_from_base[:3, :3] = rot.T
        camera_from_base[:3, 3] = -rot.T @ origin
        clip = projection(fx, fy, cx, cy, w, h) @ camera_from_base
        with _lock, self._ctx:  # type: ignore[attr-defined]
            fbo, out = self._framebuffer(int(w), int(h))
            fbo.use()  # type: ignore[attr-defined]
            # z = 0: nothing drawn (every surface drawn lies beyond the near plane)
            fbo.clear(0.0, float(self._no_hit), depth=1.0)  # type: ignore[attr-defined]
            if self._vao is not None:
                self._prog["clip_from_base"].write(clip.T.astype(np.float32).tobytes())  # type: ignore[index]
                self._prog["camera_from_base"].write(  # type: ignore[index]
                    camera_from_base.T.astype(np.float32).tobytes()
                )
                self._ctx.enable(moderngl.DEPTH_TEST)  # type: ignore[attr-defined]
                self._vao.render(moderngl.TRIANGLES)  # type: ignore[attr-defined]
            fbo.read_into(out, components=2, dtype="f4")  # type: ignore[attr-defined]
        value = out[..., 1].astype(np.int32)
        depth = out[..., 0].copy()
        np.copyto(depth, np.float32(np.inf), where=depth <= 0)
        return depth, value

    def _framebuffer(self, w: int, h: int) -> tuple[object, np.ndarray]:
        if (w, h) not in self._fbos:
            ctx = self._ctx
            colour = ctx.texture((w, h), 2, dtype="f4")  # type: ignore[attr-defined]
            depth = ctx.depth_renderbuffer((w, h))  # type: ignore[attr-defined]
            fbo = ctx.framebuffer([colour], depth)  # type: ignore[attr-defined]
            self._fbos[(w, h)] = (fbo, np.empty((h, w, 2), np.float32))
        return self._fbos[(w, h)]

    def _release_buffers(self) -> None:
        for obj in (self._vao, self._ibo, self._vbo):
            if obj is not None:
                obj.release()  # type: ignore[attr-defined]
        self._vao = self._ibo = self._vbo = None

    def close(self) -> None:
        """Free the GPU-side buffers (also done when the object is collected)."""
        with _lock, self._ctx:  # type: ignore[attr-defined]
            self._release_buffers()
            for fbo, _ in self._fbos.values():
                for a in (*fbo.color_attachments, fbo.depth_attachment):  # type: ignore[attr-defined]
                    a.release()
                fbo.release()  # type: ignore[attr-defined]
            self._fbos.clear()

    def __del__(self) -> None:
        # interpreter shutting down, context gone: nothing left to free
        with contextlib.suppress(Exception):
            self.close()
