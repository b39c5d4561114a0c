"""Other RGB-D data into ordinary takes: image-sequence folders (rigcap, TUM RGB-D, Open3D layouts) and Azure
Kinect MKV recordings. Every import goes through :class:`capture.writer.TakeWriter`; see docs/import-export.md.
"""

from __future__ import annotations

from capture.importers.azure import import_azure_kinect_mkv
from capture.importers.folder import LAYOUTS, import_folder

__all__ = ["LAYOUTS", "import_azure_kinect_mkv", "import_folder"]
