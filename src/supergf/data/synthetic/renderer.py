"""The town on the GPU (or Mesa's llvmpipe): textures and static meshes uploaded once, parked cars
swapped per traversal, one call per view giving the sensor image and the exact z-depth."""

from __future__ import annotations

import numpy as np

from supergf.data.synthetic.conditions import Condition
from supergf.data.synthetic.gl import GLRenderer, Mesh
from supergf.data.synthetic.scene import Town
from supergf.data.synthetic.textures import TextureLibrary

PAINT = np.full((4, 4, 4), 255, np.uint8)  # plain white: road markings, lamp heads


class TownRenderer:
    """Renders views of `town` at width x height with the textures of `library`."""

    def __init__(self, town: Town, library: TextureLibrary, width: int, height: int) -> None:
        self.town = town
        self.gl = GLRenderer(width, height)
        self.texture_counts = {category: len(images) for category, images in library.items()}
        library = {**library, "paint": [PAINT]}
        self.textures = {
            f"{category}/{i}": self.gl.texture(image) for category, images in library.items() for i, image in enumerate(images)
        }
        self.static = [self.gl.mesh(vertices, self.textures[material]) for material, vertices in town.vertices().items()]
        self.dynamic: list[Mesh] = []

    @property
    def size(self) -> tuple[int, int]:
        return self.gl.width, self.gl.height

    def set_dynamic(self, meshes: dict[str, np.ndarray]) -> None:
        """Replace what moves between traversals (parked cars) by `meshes` {material: vertices}."""
        for mesh in self.dynamic:
            mesh.release()
        self.dynamic = [self.gl.mesh(vertices, self.textures[material]) for material, vertices in meshes.items()]

    def radiance(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, condition: Condition) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free colour (H, W, 3) float32 in [0, 1] and z-depth (H, W) float32 metres, 0 on the sky."""
        center = -R.T @ t
        lamps = self.town.lamps[np.argsort(np.linalg.norm(self.town.lamps - center, axis=1))]
        return self.gl.render(self.static + self.dynamic, R, t, K, condition.uniforms(lamps))

    def render(
        self, R: np.ndarray, t: np.ndarray, K: np.ndarray, condition: Condition, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """The camera's RGB uint8 image (H, W, 3) under `condition` and the z-depth (H, W) float32."""
        rgb, depth = self.radiance(R, t, K, condition)
        return condition.sensor(rgb, rng), depth

    def release(self) -> None:
        self.gl.release()
