"""The through-the-lens browser UI (paper Fig. 5): camera view, 3D model preview, commands."""

from ttl_drake.ui.through_the_lens_ui import MakeThroughTheLensUI, ThroughTheLensUI

__all__ = ["MakeThroughTheLensUI", "ThroughTheLensUI"]
