"""Learning the task's C-space from demonstrations: segmentation, data sets, regression."""
