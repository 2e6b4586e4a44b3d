"""The scene camera -> core.scene.Camera: frame, resolution and border, thin lens."""
from __future__ import annotations

import numpy as np

from ..core.scene import Camera

class ExportError(RuntimeError):
    """The scene cannot be rendered (no camera, unsupported camera type, ...)."""


def render_size(render) -> tuple[int, int]:
    """Full-frame pixels, as Blender computes them (resolution x percentage / 100)."""
    pct = int(render.resolution_percentage)
    return int(render.resolution_x) * pct // 100, int(render.resolution_y) * pct // 100


def border_region(render, width: int, height: int):
    """The border in core pixels (x0, y0, x1, y1), row 0 at the top; None = full frame."""
    if not render.use_border:
        return None
    x0 = int(render.border_min_x * width)
    x1 = int(render.border_max_x * width)
    yb0 = int(render.border_min_y * height)   # Blender: measured from the bottom
    yb1 = int(render.border_max_y * height)
    x0, x1 = max(0, min(x0, width)), max(0, min(x1, width))
    yb0, yb1 = max(0, min(yb0, height)), max(0, min(yb1, height))
    if x1 <= x0 or yb1 <= yb0:
        raise ExportError("the render border is empty")
    region = (x0, height - yb1, x1, height - yb0)
    if region == (0, 0, width, height):
        return None
    return region


def convert_camera(depsgraph, scene, cam_ob, warnings: list) -> Camera:
    if cam_ob is None:
        raise ExportError(f"scene '{scene.name}' has no active camera")
    if cam_ob.type != "CAMERA":
        raise ExportError(f"the active camera '{cam_ob.name}' is not a camera object")
    cam_eval = cam_ob.evaluated_get(depsgraph)
    data = cam_eval.data
    if data.type not in ("PERSP", "ORTHO"):
        raise ExportError(f"camera '{cam_ob.name}': {data.type} cameras are not supported yet "
                          "(use perspective or orthographic)")
    corners = np.array([tuple(v) for v in data.view_frame(scene=scene)], np.float64)
    if data.type == "PERSP":
        xy = corners[:, :2] / (-corners[:, 2:3])
    else:
        xy = corners[:, :2]
    frame = (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
    M = np.array(cam_eval.matrix_world, np.float64)
    scale = np.linalg.norm(M[:3, :3], axis=0)
    M[:3, :3] = M[:3, :3] / np.where(scale > 0, scale, 1.0)
    width, height = render_size(scene.render)
    return Camera(kind=data.type, to_world=M, frame=frame, clip_start=float(data.clip_start),
                  clip_end=float(data.clip_end), width=width, height=height,
                  region=border_region(scene.render, width, height),
                  filter_width=float(scene.render.filter_size), **thin_lens(data, M))


def thin_lens(data, M: np.ndarray) -> dict:
    """Camera.lens_* fields from Blender's depth of field, as Cycles' blender/camera.cpp:
    aperture radius = focal length / (2 f-stop) with the focal length in mm taken as 1e-3
    scene units (orthographic: 1 / (2 f-stop)); no scene unit scale.  Without DOF: none."""
    dof = getattr(data, "dof", None)
    if dof is None or not dof.use_dof:
        return {}
    fstop = max(float(dof.aperture_fstop), 1e-5)
    radius = 1.0 / (2.0 * fstop) if data.type == "ORTHO" else float(data.lens) * 1e-3 / (2.0 * fstop)
    return dict(lens_radius=radius, focus_distance=focus_distance(dof, M),
                aperture_blades=int(dof.aperture_blades), aperture_rotation=float(dof.aperture_rotation),
                aperture_ratio=float(dof.aperture_ratio))


def focus_distance(dof, M: np.ndarray) -> float:
    """The focus distance, or the focus object's (or its bone's) distance along the camera's
    view axis (Cycles' blender_camera_focal_distance: |view axis . (camera - target)|)."""
    target = dof.focus_object
    if target is None:
        return float(dof.focus_distance)
    T = np.array(target.matrix_world, np.float64)
    bone_name = getattr(dof, "focus_subtarget", "")
    if target.pose is not None and bone_name and bone_name in target.pose.bones:
        T = T @ np.array(target.pose.bones[bone_name].matrix, np.float64)
    axis = M[:3, 2] / max(np.linalg.norm(M[:3, 2]), 1e-300)
    return float(abs(axis @ (M[:3, 3] - T[:3, 3])))
