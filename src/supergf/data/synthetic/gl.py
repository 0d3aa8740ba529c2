"""The one module that talks to moderngl: a headless EGL context, textures, meshes and an
offscreen framebuffer that yields colour and metric z-depth of one exact pinhole view.

Projection: camera coordinates follow COLMAP (x right, y down, z forward, x_cam = R X + t) and
pixel centres sit at integers, so pixel (u, v) covers [u - 0.5, u + 0.5]. The clip transform maps
v = 0 to the bottom row of the framebuffer, which is the first row glReadPixels returns, so the
read-back needs no flip. Depth is written by the fragment shader as the interpolated camera z
into an R32F target: it is exact up to float32, not a re-linearised depth buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np

from supergf.data.synthetic.shaders import SCENE_FRAGMENT, SCENE_VERTEX, SKY_FRAGMENT, SKY_VERTEX
from supergf.errors import SupergfError

# Vertex layout of every mesh: position (3), normal (3), uv (2), tint (3), flags (2: emissive, kind).
VERTEX_FORMAT = "3f 3f 2f 3f 2f"
VERTEX_ATTRIBUTES = ("in_pos", "in_normal", "in_uv", "in_tint", "in_flags")
FLOATS_PER_VERTEX = 13
MAX_LAMPS = 16


class RendererError(SupergfError):
    pass


@dataclass
class Mesh:
    """A triangle list drawn with one texture."""

    vao: moderngl.VertexArray
    vbo: moderngl.Buffer
    texture: moderngl.Texture

    def release(self) -> None:
        self.vao.release()
        self.vbo.release()


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """4x4 clip transform of camera coordinates for intrinsics K (pixel centres at integers)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array(
        [
            [2 * fx / width, 0, 2 * (cx + 0.5) / width - 1, 0],
            [0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0],
            [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, 1, 0],
        ]
    )


class GLRenderer:
    """Offscreen renderer of width x height views; one per process and image size.

    lod_bias: mipmap level offset of every texture lookup (negative = sharper, more aliasing).
    """

    def __init__(self, width: int, height: int, near: float = 0.1, far: float = 1000.0, lod_bias: float = -1.0) -> None:
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as err:  # moderngl raises bare Exceptions for missing EGL/Mesa
            raise RendererError(
                f"cannot create a headless OpenGL (EGL) context: {err}. Install Mesa's EGL "
                "(e.g. apt-get install libegl1 libgl1-mesa-dri) or run on a machine with a GPU driver."
            ) from None
        self.width, self.height, self.near, self.far = width, height, near, far
        self.lod_bias = lod_bias
        self.scene_program = self.ctx.program(vertex_shader=SCENE_VERTEX, fragment_shader=SCENE_FRAGMENT)
        self.sky_program = self.ctx.program(vertex_shader=SKY_VERTEX, fragment_shader=SKY_FRAGMENT)
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype="f4")
        self._sky_vbo = self.ctx.buffer(quad.tobytes())
        self._sky_vao = self.ctx.vertex_array(self.sky_program, [(self._sky_vbo, "2f", "in_pos")])
        self._color = self.ctx.texture((width, height), 4)
        self._depth = self.ctx.texture((width, height), 1, dtype="f4")
        self._zbuffer = self.ctx.depth_renderbuffer((width, height))
        self.fbo = self.ctx.framebuffer(color_attachments=[self._color, self._depth], depth_attachment=self._zbuffer)

    def texture(self, rgba: np.ndarray) -> moderngl.Texture:
        """A mipmapped, repeating texture from an RGBA uint8 (H, W, 4) array (row 0 = v = 0)."""
        h, w = rgba.shape[:2]
        tex = self.ctx.texture((w, h), 4, data=np.ascontiguousarray(rgba, dtype=np.uint8).tobytes())
        tex.build_mipmaps()
        tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        # No anisotropic filtering: llvmpipe's is orders of magnitude slower (100 s for one grazing view).
        tex.repeat_x = tex.repeat_y = True
        return tex

    def mesh(self, vertices: np.ndarray, texture: moderngl.Texture) -> Mesh:
        """A mesh of triangles from vertices (3T, FLOATS_PER_VERTEX) float32."""
        vbo = self.ctx.buffer(np.ascontiguousarray(vertices, dtype="f4").tobytes())
        vao = self.ctx.vertex_array(self.scene_program, [(vbo, VERTEX_FORMAT, *VERTEX_ATTRIBUTES)])
        return Mesh(vao=vao, vbo=vbo, texture=texture)

    def render(
        self, meshes: list[Mesh], R: np.ndarray, t: np.ndarray, K: np.ndarray, uniforms: dict[str, object]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Colour (H, W, 3) float32 in [0, 1] and z-depth (H, W) float32 in metres (0 = sky)."""
        self.fbo.use()
        self.ctx.viewport = (0, 0, self.width, self.height)
        self.ctx.disable(moderngl.CULL_FACE)
        self.ctx.disable(moderngl.DEPTH_TEST)
        self.fbo.clear(depth=1.0)
        self._set_common(self.sky_program, R, t, K, uniforms)
        self._sky_vao.render(moderngl.TRIANGLE_STRIP)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._set_common(self.scene_program, R, t, K, uniforms)
        self.scene_program["u_projection"].write(
            projection_matrix(K, self.width, self.height, self.near, self.far).T.astype("f4").tobytes()
        )
        for mesh in meshes:
            mesh.texture.use(0)
            mesh.vao.render(moderngl.TRIANGLES)
        color = np.frombuffer(self.fbo.read(components=3, attachment=0), dtype=np.uint8)
        depth = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="f4"), dtype=np.float32)
        shape = (self.height, self.width)
        return color.reshape(*shape, 3).astype(np.float32) / 255.0, depth.reshape(shape).copy()

    def _set_common(self, program: moderngl.Program, R, t, K, uniforms: dict[str, object]) -> None:
        # GLSL matrices are column-major: the bytes of M.T (row-major) are M's columns.
        matrices = {"u_R": np.asarray(R), "u_K_inv": np.linalg.inv(K)}
        values = {
            "u_t": tuple(float(v) for v in t),
            "u_size": (float(self.width), float(self.height)),
            "u_lod_bias": self.lod_bias,
            **uniforms,
        }
        for name, matrix in matrices.items():
            if name in program:
                program[name].write(matrix.astype("f4").T.copy().tobytes())
        for name, value in values.items():
            if name in program:  # the compiler drops uniforms a program does not use
                program[name].value = value

    def release(self) -> None:
        self.ctx.release()
