"""Figures with OpenCV (no matplotlib needed): 3D boxes on images, bird's-eye views, depth maps."""

from jaxvision3d.viz.draw import bev_image, colorize_depth, draw_boxes3d, draw_polylines

__all__ = ["colorize_depth", "draw_boxes3d", "draw_polylines", "bev_image"]
