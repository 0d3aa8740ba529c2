"""A procedural town with exact ground truth: poses, intrinsics, metric depth and FoV-overlap
labels for every image, under day, dusk, night, overcast and season conditions.

`render_town(preset, out_dir, seed)` writes it to disk (docs/synthetic.md has the layout);
nothing is rendered (and no OpenGL context made) until it is called.
"""

from supergf.data.synthetic.labels import Overlaps, correct_matches, fov_overlap, read_overlaps, transfer_points
from supergf.data.synthetic.town import PRESETS, render_town

__all__ = ["PRESETS", "Overlaps", "correct_matches", "fov_overlap", "read_overlaps", "render_town", "transfer_points"]
