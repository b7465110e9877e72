"""Removing the teacher's noise: task-level state sequence and path-level denoising."""
