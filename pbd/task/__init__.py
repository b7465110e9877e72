"""The task model: geometry, primitive contacts and their C-surfaces, clearance."""

from pbd.task.geometry import Polygon, Support, TaskGeometry, load_default_task, load_task

__all__ = ["Polygon", "Support", "TaskGeometry", "load_task", "load_default_task"]
