"""Geometry and calibration: camera models, transforms, targets, detection, solvers, reports.

Pure code: never imports ``rig``, depthai, serial or the web stack.
"""
