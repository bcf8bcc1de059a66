"""Figures with OpenCV (no matplotlib needed): 3D boxes on images, bird's-eye views, depth maps."""

from jaxvision3d.viz.draw import (
    bev_image,
    bev_point_clouds,
    colorize_depth,
    draw_boxes3d,
    draw_polylines,
)

__all__ = ["bev_image", "bev_point_clouds", "colorize_depth", "draw_boxes3d", "draw_polylines"]
